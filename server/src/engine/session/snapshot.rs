//! A session taken out of one replica and put into another (handoff): what
//! its later requests read, and nothing they can recompute.
//!
//! Raw frames and states are kept exactly as the retention rule left them;
//! decoded frames, motion masks and image tokens stay behind, because a
//! session that recomputes them gives bit-identical requests (the cache
//! tests). The noise of a request derives from the seed and the step, so
//! the seed is all the sampler needs.

use super::frames::{CameraHistory, RawFrame};
use super::validate::{step_error, tokenize};
use super::{Session, SessionContext, SessionStats};
use crate::engine::error::EngineError;
use crate::engine::rtc::SentChunk;
use crate::engine::types::{ImageInput, OpenSession};
use crate::temporal::Schedule;

/// Where a session's schedule stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScheduleState {
    /// The first aligned step (the phase).
    pub origin: u64,
    /// The episode's first step.
    pub episode_start: u64,
    /// The next step a chunk is due at.
    pub next_due: u64,
}

/// A session's state, independent of any replica.
#[derive(Debug, Clone)]
pub struct SessionSnapshot {
    /// How it was opened: its id, client, instruction, cameras, L, seed,
    /// control rate, real-time chunking overrides and queueing.
    pub open: OpenSession,
    /// The prompt in force.
    pub prompt: String,
    /// The episode counter.
    pub episode: u64,
    /// `None` until the episode's first observation.
    pub schedule: Option<ScheduleState>,
    /// The states kept, ascending by step.
    pub states: Vec<(u64, Vec<f32>)>,
    /// The raw frames kept, per camera ascending by step.
    pub frames: Vec<(u64, ImageInput)>,
    /// The last chunk sent (real-time chunking's next leftover).
    pub last_chunk: Option<SentChunk>,
    /// Latencies of the recent chunks, ms (real-time chunking's delay).
    pub latencies_ms: Vec<f64>,
    /// The session's counters, carried on.
    pub stats: SessionStats,
    /// Requests replaced while they waited, so far.
    pub superseded: u64,
}

impl SessionSnapshot {
    /// The bytes of frame and state data it carries.
    pub fn payload_bytes(&self) -> usize {
        let frames: usize = self.frames.iter().map(|(_, f)| f.data.len()).sum();
        let states: usize = self.states.iter().map(|(_, s)| s.len() * 4).sum();
        frames + states
    }
}

impl Session {
    /// The session's state for another replica.
    pub fn snapshot(&self, ctx: &SessionContext) -> SessionSnapshot {
        let mut open = self.open.clone();
        open.session_id = Some(self.id.clone());
        open.execute_steps = Some(self.execute_steps);
        open.seed = Some(self.seed);
        let mut frames = Vec::new();
        for (slot, cam) in self.cams.iter().enumerate() {
            for (step, e) in cam.frames.iter() {
                frames.push((step, e.raw.as_input(&ctx.cameras[slot])));
            }
        }
        let (last_chunk, latencies_ms) = self
            .write_back
            .with_last_chunk(|c, l| (c.cloned(), l.to_vec()));
        SessionSnapshot {
            open,
            prompt: self.prompt.clone(),
            episode: self.episode,
            schedule: self.schedule.as_ref().map(|s| ScheduleState {
                origin: s.origin(),
                episode_start: s.episode_start(),
                next_due: self.next_due,
            }),
            states: self.states.iter().map(|(s, v)| (s, v.clone())).collect(),
            frames,
            last_chunk,
            latencies_ms,
            stats: self.stats.clone(),
            superseded: self.write_back.superseded(),
        }
    }

    /// A session continuing `snap` here; every part is checked against
    /// this replica's model first, and a refusal names the part.
    pub fn restore(snap: SessionSnapshot, ctx: &SessionContext) -> Result<Self, EngineError> {
        let id = snap.open.session_id.clone().ok_or_else(|| {
            EngineError::invalid("session_id", "a handed-off session needs its id")
        })?;
        let mut s = Session::new(id, &snap.open, ctx)?;
        if snap.prompt != s.prompt {
            s.tokens = tokenize(ctx, &snap.prompt, "prompt")?;
            s.prompt = snap.prompt;
        }
        s.episode = snap.episode;
        if let Some(st) = snap.schedule {
            s.schedule = Some(Schedule::with_origin(
                ctx.set.clone(),
                s.execute_steps,
                st.episode_start,
                st.origin,
            ));
            s.next_due = st.next_due;
        }
        for (i, (step, values)) in snap.states.into_iter().enumerate() {
            if values.len() != ctx.state_dim {
                return Err(EngineError::invalid(
                    format!("states[{i}]"),
                    format!(
                        "{} values, the model's state has {}",
                        values.len(),
                        ctx.state_dim
                    ),
                ));
            }
            s.states.push(step, values).map_err(step_error)?;
        }
        for (i, (step, img)) in snap.frames.into_iter().enumerate() {
            let field = format!("frames[{i}]");
            let slot = ctx
                .cameras
                .iter()
                .position(|c| *c == img.camera)
                .filter(|&slot| s.present[slot])
                .ok_or_else(|| {
                    EngineError::invalid(
                        format!("{field}.camera"),
                        format!("{:?} is not one of the session's cameras", img.camera),
                    )
                })?;
            super::validate::check_header(&img, &field)?;
            let cam: &mut CameraHistory = &mut s.cams[slot];
            cam.frames
                .push(step, RawFrame::from_input(img).into_entry())
                .map_err(step_error)?;
        }
        if let Some(chunk) = snap.last_chunk {
            if chunk.action_dim == 0
                || chunk.action_dim > ctx.action_pad
                || chunk.actions.len() != chunk.action_dim * ctx.chunk
            {
                return Err(EngineError::invalid(
                    "last_chunk",
                    format!(
                        "{} actions of width {}: the model's chunks are {} actions of width at most {}",
                        chunk.actions.len(),
                        chunk.action_dim,
                        ctx.chunk,
                        ctx.action_pad
                    ),
                ));
            }
            s.write_back.restore_last_chunk(chunk, &snap.latencies_ms);
        }
        s.write_back.restore_superseded(snap.superseded);
        s.stats = snap.stats;
        Ok(s)
    }

    /// The first step this session has not seen: where a client sends on
    /// after the session moved.
    pub fn next_unseen_step(&self) -> u64 {
        self.states.latest_step().map_or(0, |s| s + 1)
    }
}
