//! What goes in and out of the engine, independent of any wire format.

use crate::imaging::ImageFormat;
use bytes::Bytes;
use serde::Serialize;

/// One camera image as a client sent it.
#[derive(Debug, Clone)]
pub struct ImageInput {
    /// The camera's name, one of the model's (`PolicyInfo::cameras`).
    pub camera: String,
    /// How `data` is laid out: raw pixels or an encoded image.
    pub format: ImageFormat,
    /// Required for raw pixels; for encoded images 0 or the encoded size.
    pub width: u32,
    /// Height in pixels, as `width`.
    pub height: u32,
    /// The raw pixels or the encoded file's bytes.
    pub data: Bytes,
}

/// One control step's observation.
#[derive(Debug, Clone)]
pub struct Observation {
    /// The session the observation belongs to.
    pub session_id: String,
    /// The control step, 0-based within the episode and strictly increasing.
    pub step: u64,
    /// The images of this step, at most one per camera.
    pub images: Vec<ImageInput>,
    /// Unnormalised proprioceptive state.
    pub state: Vec<f32>,
    /// Replaces the session's prompt from this step on.
    pub prompt: Option<String>,
    /// Real-time chunking: the steps this chunk will arrive late, as the
    /// client measures it (else the server estimates it).
    pub rtc_delay: Option<u32>,
    /// Sent again after a move: dropped if the session has seen its step.
    pub resent: bool,
}

/// When an observation is answered with a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkWhen {
    /// Only when the schedule has one due at this step (streaming).
    Due,
    /// At this step in any case (unary inference).
    Always,
}

/// A request to start a session.
#[derive(Debug, Clone, Default)]
pub struct OpenSession {
    /// The task instruction, the prompt until an observation overrides it.
    pub instruction: String,
    /// Cameras the client sends; empty means all of the model's.
    pub cameras: Vec<String>,
    /// L, the actions executed per chunk (within `1..=chunk_length`); the
    /// engine's or checkpoint's default when absent.
    pub execute_steps: Option<u32>,
    /// Seed of the flow-matching noise (0 when absent): the same seed and
    /// observations give the same chunks.
    pub seed: Option<u64>,
    /// Who asks (API key or peer address): for per-client session limits.
    pub client: String,
    /// A client-chosen id (Zenoh key expressions, openpi connections);
    /// the engine makes one when absent.
    pub session_id: Option<String>,
    /// The client's control rate, for the real-time chunking delay.
    pub control_hz: Option<f32>,
    /// The session's real-time chunking overrides of the server's settings.
    pub rtc: super::rtc::RtcOverrides,
    /// Queue every due request (replays) instead of keeping only the
    /// newest waiting (robots).
    pub every_chunk: bool,
    /// The door that opened it: a drain's handoff moves each door's own.
    pub door: Door,
}

/// The transport a session was opened through.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Door {
    /// gRPC (and in-process callers).
    #[default]
    Grpc,
    /// Zenoh.
    Zenoh,
    /// openpi's websocket protocol.
    Openpi,
}

/// What the served model expects and how chunks are scheduled.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PolicyInfo {
    /// The checkpoint's name (its directory name).
    pub model: String,
    /// The server's version (`CARGO_PKG_VERSION`).
    pub version: String,
    /// Camera names, in the model's slot order.
    pub cameras: Vec<String>,
    /// The model's input width in pixels; images are resized with padding to it.
    pub image_width: u32,
    /// The model's input height in pixels.
    pub image_height: u32,
    /// Values in an observation's state.
    pub state_dim: u32,
    /// Values per action.
    pub action_dim: u32,
    /// Actions per predicted chunk.
    pub chunk_length: u32,
    /// L: actions a client executes from each chunk before the next one.
    pub execute_steps: u32,
    /// The sampling set K: history offsets into the past, in steps, without 0.
    pub offsets: Vec<u32>,
    /// The name of the sampling scheme that produced `offsets`.
    pub sampling_scheme: String,
    /// How the hindsight image reaches the vision encoder, by name.
    pub fusion: String,
    /// Whether past states are part of the model's input.
    pub state_history: bool,
    /// Frames an aligned request reuses from the previous one at steady state.
    pub reused_from_previous: u32,
    /// Frames computed anew per aligned request at steady state, per camera.
    pub new_frames_per_request: u32,
    /// The most requests one model call batches.
    pub max_batch: u32,
}

/// Milliseconds per stage of one request.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timing {
    /// Waiting in the model queue.
    pub queue_ms: f64,
    /// Validating, decoding and preparing the observation's frames and state.
    pub preprocess_ms: f64,
    /// The vision encoder.
    pub vision_ms: f64,
    /// The prefix (image and prompt tokens) pass of the model.
    pub prefix_ms: f64,
    /// The flow-matching denoising steps.
    pub denoise_ms: f64,
    /// From the observation's arrival at the engine to the chunk's completion.
    pub total_ms: f64,
    /// Requests that shared the model call.
    pub batch_size: u32,
}

/// Per-request work: what the history caches saved.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CacheReport {
    /// Frames (summed over cameras) read from the cache.
    pub frames_reused: u32,
    /// Frames decoded and prepared for this request.
    pub frames_computed: u32,
    /// Motion masks (CTE frame pairs) reused from the cache.
    pub pairs_reused: u32,
    /// Motion masks (CTE frame pairs) computed for this request.
    pub pairs_computed: u32,
}

/// An action chunk, unnormalised.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// The session the chunk answers.
    pub session_id: String,
    /// The control step of the first action (the observation's step).
    pub start_step: u64,
    /// Actions in the chunk (the model's chunk length).
    pub horizon: u32,
    /// Values per action.
    pub action_dim: u32,
    /// L: the client executes this many actions; the next chunk is due at
    /// `start_step + execute_steps`.
    pub execute_steps: u32,
    /// Row-major `horizon × action_dim`.
    pub actions: Vec<f32>,
    /// Where the request's time went.
    pub timing: Timing,
    /// Whether `start_step` was a scheduled (due) step.
    pub aligned: bool,
    /// What the history caches saved for this request.
    pub cache: CacheReport,
    /// The step at which the session's next chunk is due.
    pub next_step: u64,
    /// Set when real-time chunking steered the chunk.
    pub rtc: Option<super::rtc::RtcReport>,
    /// Steps of the session whose requests this chunk's replaced while
    /// they waited for the model (newest wins), oldest first.
    pub superseded_steps: Vec<u64>,
}

/// What `open_session` returns.
#[derive(Debug, Clone)]
pub struct SessionOpened {
    /// The session's id, given by the client or made by the engine.
    pub session_id: String,
    /// The served model's contract.
    pub info: PolicyInfo,
    /// The session's L, which may differ from `info.execute_steps`.
    pub execute_steps: u32,
}

/// A session as the HTTP API shows it.
#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    /// The session's id.
    pub session_id: String,
    /// Who opened it (API key or peer address).
    pub client: String,
    /// The task instruction given at open.
    pub instruction: String,
    /// The cameras the client sends.
    pub cameras: Vec<String>,
    /// The session's L.
    pub execute_steps: u32,
    /// Episodes ended by a reset so far (0 for the first).
    pub episode: u64,
    /// The step the current episode's schedule started at; `None` before its
    /// first observation.
    pub episode_start: Option<u64>,
    /// The latest step ingested, if any.
    pub last_step: Option<u64>,
    /// The step at which the next chunk is due, once the episode has started.
    pub next_step: Option<u64>,
    /// Observations ingested.
    pub steps_seen: u64,
    /// Requests sent to the model.
    pub requests: u64,
    /// Of `requests`, those at a scheduled step.
    pub aligned_requests: u64,
    /// Frames reused from the cache, over all requests.
    pub cache_hits: u64,
    /// Frames computed, over all requests.
    pub cache_misses: u64,
    /// Frames the session's history holds.
    pub frames_held: usize,
    /// Bytes the history holds: raw and prepared frames, pending image tokens.
    pub bytes_held: usize,
    /// Milliseconds since the session's last activity.
    pub idle_ms: u64,
    /// The timing of the session's last chunk.
    pub last_timing: Option<Timing>,
    /// Due requests replaced by newer ones while they waited (newest wins).
    pub superseded_requests: u64,
    /// Whether the last request made a hindsight image for any camera.
    pub has_hindsight: bool,
    /// Cameras that have a hindsight image (from the last request).
    pub hindsight_cameras: Vec<String>,
}
