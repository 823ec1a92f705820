//! A session taken out of one replica and put into another (handoff): what
//! its later requests read, and nothing they can recompute.
//!
//! Frames and states are kept exactly as the retention rule left them: a
//! frame as received, or its prepared luma (and the newest frame's pixels)
//! where that stands in for it. Other decoded frames, motion masks and
//! image tokens stay behind, because a session that recomputes them gives
//! bit-identical requests (the cache tests). The noise of a request derives
//! from the seed and the step, so the seed is all the sampler needs.

use super::frames::{CameraHistory, FrameEntry, RawFrame};
use super::validate::step_error;
use super::{Prompt, Session, SessionContext, SessionStats};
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

/// One stored frame of a session, as the retention rule keeps it.
#[derive(Debug, Clone)]
pub enum StoredFrame {
    /// As its client sent it.
    Raw(ImageInput),
    /// At the model's input size, standing in for the raw frame: its luma
    /// and, for a camera's newest frame, its RGB planes.
    Prepared {
        /// The camera that sent it.
        camera: String,
        /// Luma, row-major, `image_size²` values.
        luma: Vec<f32>,
        /// R, G and B planes (`3 · image_size²` values), for a camera's
        /// newest frame only.
        pixels: Option<Vec<f32>>,
    },
}

impl StoredFrame {
    /// The camera that sent it.
    pub fn camera(&self) -> &str {
        match self {
            Self::Raw(img) => &img.camera,
            Self::Prepared { camera, .. } => camera,
        }
    }

    /// Bytes of frame data it carries.
    pub fn payload_bytes(&self) -> usize {
        match self {
            Self::Raw(img) => img.data.len(),
            Self::Prepared { luma, pixels, .. } => {
                (luma.len() + pixels.as_ref().map_or(0, Vec::len)) * std::mem::size_of::<f32>()
            }
        }
    }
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
    /// The frames kept, per camera ascending by step.
    pub frames: Vec<(u64, StoredFrame)>,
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
        let frames: usize = self.frames.iter().map(|(_, f)| f.payload_bytes()).sum();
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
            let camera = &ctx.cameras[slot];
            for (step, e) in cam.frames.iter() {
                // Every entry holds its raw bytes or its prepared form.
                let stored = match (&e.raw, &e.prepared) {
                    (Some(raw), _) => StoredFrame::Raw(raw.as_input(camera)),
                    (None, Some(p)) => StoredFrame::Prepared {
                        camera: camera.clone(),
                        luma: p.luma.to_vec(),
                        pixels: p.pixels.as_ref().map(|px| px.data.clone()),
                    },
                    (None, None) => continue,
                };
                frames.push((step, stored));
            }
        }
        let (last_chunk, latencies_ms) = self
            .write_back
            .with_last_chunk(|c, l| (c.cloned(), l.to_vec()));
        SessionSnapshot {
            open,
            prompt: self.prompt.text.clone(),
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
        if snap.prompt != s.prompt.text {
            s.prompt = Prompt::new(ctx, &snap.prompt, "prompt")?;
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
        for (i, (step, frame)) in snap.frames.into_iter().enumerate() {
            let field = format!("frames[{i}]");
            let slot = ctx
                .cameras
                .iter()
                .position(|c| c == frame.camera())
                .filter(|&slot| s.present[slot])
                .ok_or_else(|| {
                    EngineError::invalid(
                        format!("{field}.camera"),
                        format!("{:?} is not one of the session's cameras", frame.camera()),
                    )
                })?;
            let entry = match frame {
                StoredFrame::Raw(img) => {
                    super::validate::check_header(&img, &field)?;
                    RawFrame::from_input(img).into_entry()
                }
                StoredFrame::Prepared { luma, pixels, .. } => {
                    FrameEntry::from_prepared(luma, pixels, ctx.image_size)
                        .map_err(|e| EngineError::invalid(format!("{field}.prepared"), e))?
                }
            };
            let cam: &mut CameraHistory = &mut s.cams[slot];
            cam.frames.push(step, entry).map_err(step_error)?;
        }
        // A camera's newest frame is the current frame of the next request.
        for (slot, cam) in s.cams.iter().enumerate() {
            if let Some((step, e)) = cam.frames.iter().last() {
                if !e.has_pixels() {
                    return Err(EngineError::invalid(
                        "frames",
                        format!(
                            "the newest frame of camera {:?} (step {step}) has no pixels",
                            ctx.cameras[slot]
                        ),
                    ));
                }
            }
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
