//! Conversions between the protobuf contract (gRPC and Zenoh payloads) and
//! the engine's types.

use crate::engine::{self, EngineError, SessionSnapshot};
use crate::imaging::ImageFormat;
use fibvla_proto::v1 as pb;

/// An observation from the wire; fails (invalid argument) on an image with
/// no data.
pub fn observation(o: pb::Observation) -> Result<engine::Observation, EngineError> {
    let images = o
        .images
        .into_iter()
        .enumerate()
        .map(|(i, img)| image_input(img, &format!("images[{i}]")))
        .collect::<Result<_, _>>()?;
    Ok(engine::Observation {
        session_id: o.session_id,
        step: o.step,
        images,
        state: o.state,
        prompt: o.prompt,
        rtc_delay: o.rtc_delay,
        resent: o.resent,
    })
}

/// A camera image from the wire; `field` names it in the error.
fn image_input(img: pb::Image, field: &str) -> Result<engine::ImageInput, EngineError> {
    let (format, data) = match img.data {
        Some(pb::image::Data::Jpeg(b)) => (ImageFormat::Jpeg, b),
        Some(pb::image::Data::Png(b)) => (ImageFormat::Png, b),
        Some(pb::image::Data::RawRgb(b)) => (ImageFormat::RawRgb, b),
        None => {
            return Err(EngineError::invalid(
                format!("{field}.data"),
                "no image data: set one of jpeg, png or raw_rgb",
            ))
        }
    };
    Ok(engine::ImageInput {
        camera: img.camera,
        format,
        width: img.width,
        height: img.height,
        data,
    })
}

/// A camera image for the wire.
fn image(i: engine::ImageInput) -> pb::Image {
    let data = match i.format {
        ImageFormat::Jpeg => pb::image::Data::Jpeg(i.data),
        ImageFormat::Png => pb::image::Data::Png(i.data),
        ImageFormat::RawRgb => pb::image::Data::RawRgb(i.data),
    };
    pb::Image {
        camera: i.camera,
        width: i.width,
        height: i.height,
        data: Some(data),
    }
}

/// The policy's description for the wire.
pub fn policy_info(i: &engine::PolicyInfo) -> pb::PolicyInfo {
    pb::PolicyInfo {
        cameras: i.cameras.clone(),
        image_width: i.image_width,
        image_height: i.image_height,
        state_dim: i.state_dim,
        action_dim: i.action_dim,
        chunk_length: i.chunk_length,
        execute_steps: i.execute_steps,
        offsets: i.offsets.clone(),
        sampling_scheme: i.sampling_scheme.clone(),
        fusion: i.fusion.clone(),
        state_history: i.state_history,
        model: i.model.clone(),
        version: i.version.clone(),
        reused_from_previous: i.reused_from_previous,
        new_frames_per_request: i.new_frames_per_request,
    }
}

/// A session's own info: the server's, with the session's L.
pub fn session_info(i: &engine::PolicyInfo, execute_steps: u32) -> pb::PolicyInfo {
    pb::PolicyInfo {
        execute_steps,
        ..policy_info(i)
    }
}

/// An OpenSession request from the wire, opened by `client` under
/// `session_id` (`None`: the engine names it); fails (invalid argument) on
/// an unknown `rtc.schedule`.
pub fn open_session(
    r: pb::OpenSessionRequest,
    client: String,
    session_id: Option<String>,
) -> Result<engine::OpenSession, EngineError> {
    let rtc = r.rtc.unwrap_or_default();
    let schedule = rtc
        .schedule
        .as_deref()
        .map(|s| {
            serde_json::from_value(serde_json::Value::String(s.to_string())).map_err(|_| {
                EngineError::invalid(
                    "rtc.schedule",
                    format!("{s:?} is not one of zeros, ones, linear, exp"),
                )
            })
        })
        .transpose()?;
    Ok(engine::OpenSession {
        instruction: r.instruction,
        cameras: r.cameras,
        execute_steps: r.execute_steps,
        seed: r.seed,
        client,
        session_id,
        control_hz: r.control_hz,
        every_chunk: r.every_chunk.unwrap_or(false),
        // The door sets its own (gRPC is the default).
        door: engine::Door::default(),
        rtc: engine::rtc::RtcOverrides {
            enabled: rtc.enabled,
            schedule,
            max_guidance_weight: rtc.max_guidance_weight,
            execution_horizon: rtc.execution_horizon.map(|e| e as usize),
        },
    })
}

/// A session handed off by the replica serving `model`, for the wire.
pub fn session_state(snap: SessionSnapshot, model: &str) -> pb::SessionState {
    let open = snap.open;
    let rtc = pb::RtcOptions {
        enabled: open.rtc.enabled,
        schedule: open
            .rtc
            .schedule
            .and_then(|s| match serde_json::to_value(s) {
                Ok(serde_json::Value::String(name)) => Some(name),
                _ => None,
            }),
        max_guidance_weight: open.rtc.max_guidance_weight,
        execution_horizon: open.rtc.execution_horizon.map(|e| e as u32),
    };
    pb::SessionState {
        session_id: open.session_id.unwrap_or_default(),
        model: model.to_string(),
        client: open.client,
        instruction: open.instruction,
        prompt: snap.prompt,
        cameras: open.cameras,
        execute_steps: open.execute_steps.unwrap_or_default(),
        seed: open.seed.unwrap_or_default(),
        every_chunk: open.every_chunk,
        control_hz: open.control_hz,
        rtc: Some(rtc),
        episode: snap.episode,
        schedule: snap.schedule.map(|s| pb::SessionSchedule {
            origin: s.origin,
            episode_start: s.episode_start,
            next_due: s.next_due,
        }),
        states: snap
            .states
            .into_iter()
            .map(|(step, values)| pb::StoredState { step, values })
            .collect(),
        frames: snap
            .frames
            .into_iter()
            .map(|(step, frame)| match frame {
                engine::StoredFrame::Raw(img) => pb::StoredFrame {
                    step,
                    image: Some(image(img)),
                    prepared: None,
                },
                engine::StoredFrame::Prepared {
                    camera,
                    luma,
                    pixels,
                } => pb::StoredFrame {
                    step,
                    image: None,
                    prepared: Some(pb::PreparedFrame {
                        camera,
                        luma,
                        pixels: pixels.unwrap_or_default(),
                    }),
                },
            })
            .collect(),
        last_chunk: snap.last_chunk.map(|c| pb::SentChunk {
            episode: c.episode,
            start_step: c.start,
            action_dim: c.action_dim as u32,
            actions: c.actions,
        }),
        latencies_ms: snap.latencies_ms,
        counters: Some(pb::SessionCounters {
            steps_seen: snap.stats.steps_seen,
            requests: snap.stats.requests,
            aligned_requests: snap.stats.aligned_requests,
            cache_hits: snap.stats.cache_hits,
            cache_misses: snap.stats.cache_misses,
            superseded: snap.superseded,
        }),
    }
}

/// A handed-off session from the wire, and the model that served it.
pub fn session_snapshot(s: pb::SessionState) -> Result<(SessionSnapshot, String), EngineError> {
    let open = open_session(
        pb::OpenSessionRequest {
            instruction: s.instruction,
            cameras: s.cameras,
            execute_steps: Some(s.execute_steps),
            seed: Some(s.seed),
            control_hz: s.control_hz,
            rtc: s.rtc,
            every_chunk: Some(s.every_chunk),
        },
        s.client,
        Some(s.session_id),
    )?;
    let frames = s
        .frames
        .into_iter()
        .enumerate()
        .map(|(i, f)| {
            let field = format!("frames[{i}]");
            let frame = match (f.image, f.prepared) {
                (Some(img), None) => engine::StoredFrame::Raw(image_input(img, &field)?),
                (None, Some(p)) => engine::StoredFrame::Prepared {
                    camera: p.camera,
                    luma: p.luma,
                    pixels: (!p.pixels.is_empty()).then_some(p.pixels),
                },
                (Some(_), Some(_)) => {
                    return Err(EngineError::invalid(
                        field,
                        "both an image and a prepared frame: one of them",
                    ))
                }
                (None, None) => {
                    return Err(EngineError::invalid(
                        format!("{field}.image"),
                        "missing (and no prepared frame)",
                    ))
                }
            };
            Ok((f.step, frame))
        })
        .collect::<Result<_, EngineError>>()?;
    let counters = s.counters.unwrap_or_default();
    let snap = SessionSnapshot {
        open,
        prompt: s.prompt,
        episode: s.episode,
        schedule: s.schedule.map(|s| engine::ScheduleState {
            origin: s.origin,
            episode_start: s.episode_start,
            next_due: s.next_due,
        }),
        states: s
            .states
            .into_iter()
            .map(|st| (st.step, st.values))
            .collect(),
        frames,
        last_chunk: s.last_chunk.map(|c| engine::rtc::SentChunk {
            episode: c.episode,
            start: c.start_step,
            action_dim: c.action_dim as usize,
            actions: c.actions,
        }),
        latencies_ms: s.latencies_ms,
        stats: engine::session::SessionStats {
            steps_seen: counters.steps_seen,
            requests: counters.requests,
            aligned_requests: counters.aligned_requests,
            cache_hits: counters.cache_hits,
            cache_misses: counters.cache_misses,
        },
        superseded: counters.superseded,
    };
    Ok((snap, s.model))
}

/// An action chunk, with its timing, cache and RTC reports, for the wire.
pub fn chunk(c: engine::Chunk) -> pb::ActionChunk {
    pb::ActionChunk {
        session_id: c.session_id,
        start_step: c.start_step,
        horizon: c.horizon,
        action_dim: c.action_dim,
        execute_steps: c.execute_steps,
        actions: c.actions,
        timing: Some(pb::Timing {
            queue_ms: c.timing.queue_ms,
            preprocess_ms: c.timing.preprocess_ms,
            vision_ms: c.timing.vision_ms,
            prefix_ms: c.timing.prefix_ms,
            denoise_ms: c.timing.denoise_ms,
            total_ms: c.timing.total_ms,
            batch_size: c.timing.batch_size,
        }),
        aligned: c.aligned,
        cache: Some(pb::CacheReport {
            frames_reused: c.cache.frames_reused,
            frames_computed: c.cache.frames_computed,
            pairs_reused: c.cache.pairs_reused,
            pairs_computed: c.cache.pairs_computed,
        }),
        next_step: c.next_step,
        rtc: c.rtc.map(|r| pb::RtcReport {
            inference_delay: r.inference_delay,
            first_fresh_step: r.first_fresh_step,
            leftover_steps: r.leftover_steps,
        }),
        superseded_steps: c.superseded_steps,
    }
}

/// The wire form of `e` (its code and message), for the reply to
/// `session_id` at `step`.
pub fn error_reply(e: &EngineError, session_id: &str, step: u64) -> pb::ErrorReply {
    let (moved_step, moved_to) = match e {
        EngineError::Moved {
            next_step, replica, ..
        } => (Some(*next_step), Some(replica.clone())),
        _ => (None, None),
    };
    pb::ErrorReply {
        code: e.code().as_str().to_string(),
        message: e.to_string(),
        session_id: session_id.to_string(),
        step,
        moved_step,
        moved_to,
    }
}
