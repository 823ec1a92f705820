//! One openpi connection's engine session: opened on the first observation
//! (with the cameras it carries), steps counted server-side (openpi clients
//! send none), closed with the connection.

use super::error::RequestError;
use super::mapping::KeyMap;
use super::observation::{self, Parsed};
use super::reply::{self, ServerTiming};
use crate::engine::{Engine, EngineError, Observation, OpenSession};
use crate::temporal::SparseMapping;
use bytes::Bytes;
use std::time::{Duration, Instant};

/// Frames above this are parsed on the blocking pool (CHW transposes and
/// float conversions of big images take milliseconds).
const INLINE_PARSE_BYTES: usize = 1 << 20;

/// What every connection shares.
pub struct Settings {
    pub engine: Engine,
    pub map: KeyMap,
    /// `openpi.steps_per_request` when set (the sessions' execute_steps),
    /// else `None`: the session's own execute_steps.
    pub execute_steps: Option<u32>,
    /// What the offsets resolve to with one frame per request.
    pub history: SparseMapping,
    pub default_prompt: String,
}

pub struct ConnSession {
    pub id: String,
    client: String,
    opened: Option<OpenSession>,
    next_step: u64,
    prev_total: Option<Duration>,
}

/// The engine fixes a session's cameras when it opens; saying which openpi
/// key changed beats the engine's message about its own camera names.
fn same_cameras(open: &OpenSession, parsed: &Parsed, map: &KeyMap) -> Result<(), RequestError> {
    let key_of = |camera: &str| {
        map.cameras
            .iter()
            .find(|(_, c)| c == camera)
            .map_or(camera.to_string(), |(k, _)| k.clone())
    };
    let sent: Vec<&str> = parsed.images.iter().map(|i| i.camera.as_str()).collect();
    if let Some(missing) = open.cameras.iter().find(|c| !sent.contains(&c.as_str())) {
        return Err(RequestError::field(
            &key_of(missing),
            "missing; this connection's first observation had it (a connection keeps its cameras)",
        ));
    }
    if let Some(extra) = sent.iter().find(|c| !open.cameras.iter().any(|o| o == *c)) {
        return Err(RequestError::field(
            &key_of(extra),
            "not in this connection's first observation (a connection keeps its cameras; reconnect to change them)",
        ));
    }
    Ok(())
}

impl ConnSession {
    pub fn new(id: String, client: String) -> Self {
        Self {
            id,
            client,
            opened: None,
            next_step: 0,
            prev_total: None,
        }
    }

    /// Decodes one observation frame, runs it and encodes the reply.
    pub async fn handle(&mut self, s: &Settings, frame: Bytes) -> Result<Vec<u8>, RequestError> {
        let state_dim = s.engine.info().state_dim as usize;
        let parsed = if frame.len() <= INLINE_PARSE_BYTES {
            observation::parse(&frame, &s.map, state_dim)?
        } else {
            let map = s.map.clone();
            tokio::task::spawn_blocking(move || observation::parse(&frame, &map, state_dim))
                .await
                .map_err(|e| EngineError::Internal(format!("observation decoding failed: {e}")))??
        };
        match &self.opened {
            None => self.open(s, &parsed).await?,
            Some(open) => same_cameras(open, &parsed, &s.map)?,
        }
        let obs = Observation {
            session_id: self.id.clone(),
            step: self.next_step,
            images: parsed.images,
            state: parsed.state,
            prompt: parsed.prompt,
            rtc_delay: None,
            resent: false,
        };
        let started = Instant::now();
        let chunk = match s.engine.infer(obs.clone()).await {
            // Reaped after session_ttl_s idle while the socket stayed open:
            // the history is gone, but the connection carries on.
            Err(EngineError::NotFound(_)) if !s.engine.has_session(&self.id) => {
                self.reopen(s).await?;
                s.engine.infer(obs).await?
            }
            r => r?,
        };
        let infer_ms = started.elapsed().as_secs_f64() * 1e3;
        self.next_step += chunk.execute_steps.max(1) as u64;
        Ok(reply::chunk(
            &chunk,
            ServerTiming {
                infer_ms,
                prev_total_ms: self.prev_total.map(|d| d.as_secs_f64() * 1e3),
            },
        ))
    }

    /// Records the round trip of the request just answered.
    pub fn answered(&mut self, round_trip: Duration) {
        self.prev_total = Some(round_trip);
    }

    async fn open(&mut self, s: &Settings, first: &Parsed) -> Result<(), RequestError> {
        let instruction = first
            .prompt
            .clone()
            .filter(|p| !p.is_empty())
            .unwrap_or_else(|| s.default_prompt.clone());
        let open = OpenSession {
            instruction,
            cameras: first.images.iter().map(|i| i.camera.clone()).collect(),
            execute_steps: s.execute_steps,
            seed: None,
            client: self.client.clone(),
            session_id: Some(self.id.clone()),
            door: crate::engine::Door::Openpi,
            ..OpenSession::default()
        };
        s.engine.open_session(open.clone()).await?;
        self.opened = Some(open);
        Ok(())
    }

    async fn reopen(&mut self, s: &Settings) -> Result<(), RequestError> {
        if let Some(open) = self.opened.clone() {
            tracing::info!(session = %self.id, "openpi session expired while connected; reopened with empty history");
            s.engine.open_session(open).await?;
        }
        Ok(())
    }

    /// Closes the engine session (if the connection ever opened one).
    pub fn close(&mut self, engine: &Engine) {
        if self.opened.take().is_some() {
            let _ = engine.close_session(&self.id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::ImageInput;
    use crate::imaging::ImageFormat;

    fn parsed(cameras: &[&str]) -> Parsed {
        Parsed {
            images: cameras
                .iter()
                .map(|c| ImageInput {
                    camera: c.to_string(),
                    format: ImageFormat::RawRgb,
                    width: 1,
                    height: 1,
                    data: Bytes::from_static(&[0, 0, 0]),
                })
                .collect(),
            state: Vec::new(),
            prompt: None,
        }
    }

    #[test]
    fn camera_changes_name_the_openpi_key() {
        let map = KeyMap {
            preset: "libero".into(),
            cameras: vec![
                ("observation/image".into(), "image".into()),
                ("observation/wrist_image".into(), "wrist_image".into()),
            ],
            state: "observation/state".into(),
            prompt: "prompt".into(),
        };
        let open = OpenSession {
            cameras: vec!["image".into(), "wrist_image".into()],
            ..Default::default()
        };
        assert!(same_cameras(&open, &parsed(&["image", "wrist_image"]), &map).is_ok());
        let e = same_cameras(&open, &parsed(&["image"]), &map).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("observation/wrist_image: missing"),
            "{e}"
        );
        let open = OpenSession {
            cameras: vec!["image".into()],
            ..Default::default()
        };
        let e = same_cameras(&open, &parsed(&["image", "wrist_image"]), &map).unwrap_err();
        assert!(
            e.to_string().starts_with("observation/wrist_image: not in"),
            "{e}"
        );
    }
}
