//! One client's episode state: rolling frame and state stores keyed by
//! absolute step, per-frame and per-pair caches, the schedule, and the
//! preparation of a model request from them.
//!
//! - `validate`: checks an observation completely before anything mutates.
//! - `frames`: the frame stores, their caches and eviction.
//! - `request`: a model request from the stores, one builder per fusion.
//! - `write_back`: what a chunk's answer leaves for the session, outside
//!   its lock.
//!
//! Everything here is synchronous and deterministic, so a session that uses
//! every cache and one that recomputes everything from the raw frames give
//! bit-identical requests (tested in `cache_tests`).

mod frames;
mod request;
mod snapshot;
mod validate;
mod write_back;

#[cfg(test)]
mod tests;

pub use frames::{luma_bytes, Held};
pub use request::{PreparedRequest, TokenSlot};
pub use snapshot::{ScheduleState, SessionSnapshot, StoredFrame};
pub use write_back::{FrameTokens, WriteBack};

use super::error::EngineError;
use super::types::{Observation, OpenSession, SessionSummary};
use crate::imaging::PlanarImage;
use crate::model::normalize::Normalizer;
use crate::model::text::PromptTokenizer;
use crate::model::Fusion;
use crate::temporal::cte::CteConfig;
use crate::temporal::{SamplingSet, Schedule, StepStore};
use frames::CameraHistory;
use std::sync::Arc;
use std::time::Instant;
use validate::{step_error, tokenize};

/// What every session of one engine shares: the model's input contract and
/// the history configuration.
pub struct SessionContext {
    /// The model's camera names, in slot order.
    pub cameras: Vec<String>,
    /// The model's square input size in pixels.
    pub image_size: usize,
    /// How frames are padded to `image_size` (the policy's convention).
    pub padding: crate::imaging::Padding,
    /// Values in an observation's state.
    pub state_dim: usize,
    /// Actions per predicted chunk.
    pub chunk: usize,
    /// The padded action width the model works in (≥ the action dimension).
    pub action_pad: usize,
    /// State tokens per request: 1, or one per offset with state history.
    pub state_tokens: usize,
    /// How the hindsight image reaches the vision encoder.
    pub fusion: Fusion,
    /// The sampling set: the history offsets each request samples.
    pub set: SamplingSet,
    /// Channel-wise temporal encoding (motion masks) settings.
    pub cte: CteConfig,
    /// L for sessions that do not set their own.
    pub default_execute_steps: u32,
    /// The prompt tokenizer, `None` for checkpoints without one.
    pub tokenizer: Option<Arc<PromptTokenizer>>,
    /// Normalisation statistics of states and actions.
    pub normalizer: Normalizer,
    /// Reuse per-frame and per-pair work (off: recompute from raw frames).
    pub cache: bool,
    /// Largest accepted jump between consecutive steps.
    pub max_step_gap: u64,
    /// Longest accepted instruction or prompt, in bytes.
    pub max_prompt_bytes: usize,
    /// The model's vocabulary size: token ids at or above it are refused.
    pub vocab_size: usize,
    /// The checkpoint predicts actions relative to the current state.
    pub relative_actions: bool,
    /// The sampler's starting noise is the standard normal times this.
    pub noise_scale: f32,
}

impl SessionContext {
    /// The context of a model's sessions: the engine's, and the trainer's,
    /// which replays recorded episodes through the same code.
    pub fn new(
        spec: &crate::model::ModelSpec,
        tokenizer: Option<Arc<PromptTokenizer>>,
        normalizer: Normalizer,
        execute_steps: u32,
        limits: &super::EngineConfig,
    ) -> Result<Self, crate::model::config::ConfigError> {
        let history = &spec.config.history;
        Ok(Self {
            cameras: spec.cameras.clone(),
            image_size: spec.image_size,
            padding: spec.padding(),
            state_dim: spec.state_dim,
            chunk: spec.chunk,
            action_pad: spec.action_pad,
            state_tokens: spec.state_tokens,
            fusion: history.fusion,
            set: history.sampling_set()?,
            cte: history.cte.clone(),
            default_execute_steps: execute_steps,
            tokenizer,
            normalizer,
            cache: limits.cache,
            max_step_gap: limits.max_step_gap,
            max_prompt_bytes: limits.max_prompt_bytes,
            vocab_size: spec.config.dims.vocab_size,
            relative_actions: history.relative_actions,
            noise_scale: limits.noise_scale.unwrap_or(history.noise_scale),
        })
    }
}

/// Counters shown by the HTTP API.
#[derive(Debug, Clone, Default)]
pub struct SessionStats {
    /// Observations ingested.
    pub steps_seen: u64,
    /// Requests prepared for the model.
    pub requests: u64,
    /// Of `requests`, those at a scheduled step.
    pub aligned_requests: u64,
    /// Frames reused from the cache, summed over requests.
    pub cache_hits: u64,
    /// Frames computed, summed over requests.
    pub cache_misses: u64,
}

/// A prompt and its token ids, kept as one value so that they cannot
/// disagree (a reset that restored the text but not the tokens once sent
/// the previous episode's tokens under the new episode's prompt).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Prompt {
    pub text: String,
    pub tokens: Vec<u32>,
}

impl Prompt {
    /// Tokenises `text`; an error names `field` (instruction or prompt).
    pub fn new(ctx: &SessionContext, text: &str, field: &str) -> Result<Self, EngineError> {
        Ok(Self {
            text: text.to_string(),
            tokens: tokenize(ctx, text, field)?,
        })
    }
}

/// One client's session: its prompt, schedule and the frame and state
/// history its requests sample.
pub struct Session {
    /// The session's id.
    pub id: String,
    /// Who opened it (API key or peer address).
    pub client: String,
    /// How it was opened (a handoff carries it on).
    open: OpenSession,
    /// The prompt it was opened with; every episode starts with it.
    instruction: Prompt,
    /// The prompt in force: the instruction until an observation brings another.
    prompt: Prompt,
    /// Per model camera: whether the client sends it.
    present: Vec<bool>,
    execute_steps: u32,
    seed: u64,
    schedule: Option<Schedule>,
    next_due: u64,
    episode: u64,
    cams: Vec<CameraHistory>,
    states: StepStore<Vec<f32>>,
    last_hindsight: Vec<Option<Arc<PlanarImage>>>,
    /// Shared with the engine's session table, which fills it without this
    /// session's lock.
    write_back: Arc<WriteBack>,
    /// Counters for the HTTP API.
    pub stats: SessionStats,
    /// The last open, ingest or reset, for the idle timeout.
    pub last_active: Instant,
    /// Imported over Zenoh, where both replicas may receive observations
    /// during a move: until the client resends (marked `resent`), an
    /// observation sent before it heard of the move is dropped, since it
    /// will come again in order.
    awaiting_resend: bool,
}

impl Session {
    /// A session for `open`; fails when its cameras, L or instruction are
    /// invalid for the model.
    pub fn new(id: String, open: &OpenSession, ctx: &SessionContext) -> Result<Self, EngineError> {
        let present = validate::present_cameras(open, ctx)?;
        let execute_steps = validate::execute_steps(open, ctx)?;
        let instruction = Prompt::new(ctx, &open.instruction, "instruction")?;
        Ok(Self {
            id,
            client: open.client.clone(),
            open: open.clone(),
            prompt: instruction.clone(),
            instruction,
            present,
            execute_steps,
            seed: open.seed.unwrap_or(0),
            schedule: None,
            next_due: 0,
            episode: 0,
            cams: (0..ctx.cameras.len())
                .map(|_| CameraHistory::default())
                .collect(),
            states: StepStore::new(),
            last_hindsight: vec![None; ctx.cameras.len()],
            write_back: Arc::default(),
            stats: SessionStats::default(),
            last_active: Instant::now(),
            awaiting_resend: false,
        })
    }

    /// The door that opened it.
    pub fn door(&self) -> super::Door {
        self.open.door
    }

    /// The session's L.
    pub fn execute_steps(&self) -> u32 {
        self.execute_steps
    }

    /// Where this session's chunks leave their results (tokens, timing).
    pub fn write_back(&self) -> Arc<WriteBack> {
        self.write_back.clone()
    }

    /// A new episode: history cleared, the next observation starts it.
    pub fn reset(&mut self) {
        for c in &mut self.cams {
            *c = CameraHistory::default();
        }
        self.states.clear();
        self.schedule = None;
        self.next_due = 0;
        self.episode += 1;
        // Tokens of the ended episode's frames; late ones are dropped by
        // their episode when applied.
        drop(self.write_back.take_tokens());
        self.prompt = self.instruction.clone();
        self.last_active = Instant::now();
    }

    /// Ingests one observation; returns a prepared request when a chunk is
    /// due at this step (aligned) or `force` asks for one (unary inference).
    pub fn ingest(
        &mut self,
        obs: Observation,
        ctx: &SessionContext,
        force: bool,
    ) -> Result<Option<PreparedRequest>, EngineError> {
        let started = Instant::now();
        if self.drops_for_move(&obs) {
            return Ok(None);
        }
        let by_slot = self.validate(&obs, ctx)?;
        let step = obs.step;
        let new_prompt = match &obs.prompt {
            Some(p) if !p.is_empty() && *p != self.prompt.text => {
                Some(Prompt::new(ctx, p, "prompt")?)
            }
            _ => None,
        };
        let schedule = self
            .schedule
            .clone()
            .unwrap_or_else(|| Schedule::new(ctx.set.clone(), self.execute_steps, step));
        let due = self.schedule.is_none() || step >= self.next_due;
        // Decode at ingest the frames an aligned request will sample (with
        // a frame at every step: the common case), so the request itself
        // only waits for the model. Others stay raw until someone asks.
        let decode_now =
            ctx.cache && (force || due || schedule.last_needed(step, Some(step + 1)).is_some());
        let entries = frames::entries(&obs, &by_slot, decode_now, ctx)?;
        // Everything validated: mutate.
        self.apply_write_back();
        if let Some(p) = new_prompt {
            self.prompt = p;
        }
        if self.schedule.is_none() {
            self.schedule = Some(schedule);
            self.next_due = step;
        }
        self.states.push(step, obs.state).map_err(step_error)?;
        for (cam, entry) in self.cams.iter_mut().zip(entries) {
            if let Some(e) = entry {
                cam.frames.push(step, e).map_err(step_error)?;
            }
        }
        self.stats.steps_seen += 1;
        self.last_active = Instant::now();
        if due {
            if step != self.next_due {
                // The client skipped the aligned step: the phase moves here.
                if let Some(s) = &mut self.schedule {
                    s.realign(step);
                }
            }
            self.next_due = step + self.execute_steps as u64;
        }
        let request = if due || force {
            let mut req = self.prepare(step, due, ctx)?;
            req.preprocess_ms = started.elapsed().as_secs_f64() * 1e3;
            Some(req)
        } else {
            None
        };
        // The step before a due one: what of its request does not need the
        // frame it will bring is done now, off that request's path.
        if !due && !force && ctx.cache && ctx.fusion.uses_cte() && step + 1 == self.next_due {
            self.fold_hindsight_ahead(step + 1, ctx);
        }
        self.evict(step, ctx);
        Ok(request)
    }

    /// Whether `obs` is dropped because of a move: a resent step the session
    /// has seen, or, while it waits for the client's resend, one sent
    /// before the client heard of the move (it comes again, resent).
    fn drops_for_move(&mut self, obs: &Observation) -> bool {
        if obs.resent && obs.step < self.next_unseen_step() {
            return true;
        }
        if self.awaiting_resend {
            if !obs.resent {
                return true;
            }
            self.awaiting_resend = false;
        }
        false
    }

    /// Waits for the client's resend before taking observations (a
    /// session imported over Zenoh).
    pub fn await_resend(&mut self) {
        self.awaiting_resend = true;
    }

    /// Caches the image tokens earlier chunks computed, unless their
    /// episode has ended since.
    fn apply_write_back(&mut self) {
        for t in self.write_back.take_tokens() {
            if t.episode == self.episode {
                self.store_tokens(t.camera, t.step, t.tokens);
            }
        }
    }

    /// The hindsight image of the last request for camera `camera`.
    pub fn hindsight(&self, camera: usize) -> Option<Arc<PlanarImage>> {
        self.last_hindsight.get(camera).cloned().flatten()
    }

    /// The session as the HTTP API shows it.
    pub fn summary(&self, ctx: &SessionContext) -> SessionSummary {
        let held = self.held();
        SessionSummary {
            session_id: self.id.clone(),
            client: self.client.clone(),
            instruction: self.instruction.text.clone(),
            cameras: ctx
                .cameras
                .iter()
                .zip(&self.present)
                .filter(|(_, &p)| p)
                .map(|(c, _)| c.clone())
                .collect(),
            execute_steps: self.execute_steps,
            episode: self.episode,
            episode_start: self.schedule.as_ref().map(|s| s.episode_start()),
            last_step: self.states.latest_step(),
            next_step: self.schedule.as_ref().map(|_| self.next_due),
            steps_seen: self.stats.steps_seen,
            requests: self.stats.requests,
            aligned_requests: self.stats.aligned_requests,
            cache_hits: self.stats.cache_hits,
            cache_misses: self.stats.cache_misses,
            frames_held: held.frames,
            bytes_held: held.bytes,
            idle_ms: self.last_active.elapsed().as_millis() as u64,
            last_timing: self.write_back.last_timing(),
            superseded_requests: self.write_back.superseded(),
            has_hindsight: self.last_hindsight.iter().any(|h| h.is_some()),
            hindsight_cameras: ctx
                .cameras
                .iter()
                .zip(&self.last_hindsight)
                .filter(|(_, h)| h.is_some())
                .map(|(c, _)| c.clone())
                .collect(),
        }
    }
}
