//! What goes in and out of the engine, independent of any wire format.

use crate::imaging::ImageFormat;
use bytes::Bytes;
use serde::Serialize;

/// One camera image as a client sent it.
#[derive(Debug, Clone)]
pub struct ImageInput {
    pub camera: String,
    pub format: ImageFormat,
    /// Required for raw pixels; for encoded images 0 or the encoded size.
    pub width: u32,
    pub height: u32,
    pub data: Bytes,
}

/// One control step's observation.
#[derive(Debug, Clone)]
pub struct Observation {
    pub session_id: String,
    pub step: u64,
    pub images: Vec<ImageInput>,
    /// Unnormalised proprioceptive state.
    pub state: Vec<f32>,
    pub prompt: Option<String>,
    /// Real-time chunking: the steps this chunk will arrive late, as the
    /// client measures it (else the server estimates it).
    pub rtc_delay: Option<u32>,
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
    pub instruction: String,
    /// Cameras the client sends; empty means all of the model's.
    pub cameras: Vec<String>,
    pub execute_steps: Option<u32>,
    pub seed: Option<u64>,
    /// Who asks (API key or peer address): for per-client session limits.
    pub client: String,
    /// A client-chosen id (Zenoh key expressions, openpi connections);
    /// the engine makes one when absent.
    pub session_id: Option<String>,
    /// The client's control rate, for the real-time chunking delay.
    pub control_hz: Option<f32>,
    pub rtc: super::rtc::RtcOverrides,
    /// Queue every due request (replays) instead of keeping only the
    /// newest waiting (robots).
    pub every_chunk: bool,
}

/// What the served model expects and how chunks are scheduled.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PolicyInfo {
    pub model: String,
    pub version: String,
    pub cameras: Vec<String>,
    pub image_width: u32,
    pub image_height: u32,
    pub state_dim: u32,
    pub action_dim: u32,
    pub chunk_length: u32,
    pub execute_steps: u32,
    pub offsets: Vec<u32>,
    pub sampling_scheme: String,
    pub fusion: String,
    pub state_history: bool,
    pub reused_from_previous: u32,
    pub new_frames_per_request: u32,
    pub max_batch: u32,
}

/// Milliseconds per stage of one request.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timing {
    pub queue_ms: f64,
    pub preprocess_ms: f64,
    pub vision_ms: f64,
    pub prefix_ms: f64,
    pub denoise_ms: f64,
    pub total_ms: f64,
    pub batch_size: u32,
}

/// Per-request work: what the history caches saved.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CacheReport {
    pub frames_reused: u32,
    pub frames_computed: u32,
    pub pairs_reused: u32,
    pub pairs_computed: u32,
}

/// An action chunk, unnormalised.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub session_id: String,
    pub start_step: u64,
    pub horizon: u32,
    pub action_dim: u32,
    pub execute_steps: u32,
    /// Row-major `horizon × action_dim`.
    pub actions: Vec<f32>,
    pub timing: Timing,
    pub aligned: bool,
    pub cache: CacheReport,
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
    pub session_id: String,
    pub info: PolicyInfo,
    /// The session's L, which may differ from `info.execute_steps`.
    pub execute_steps: u32,
}

/// A session as the HTTP API shows it.
#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    pub session_id: String,
    pub client: String,
    pub instruction: String,
    pub cameras: Vec<String>,
    pub execute_steps: u32,
    pub episode: u64,
    pub episode_start: Option<u64>,
    pub last_step: Option<u64>,
    pub next_step: Option<u64>,
    pub steps_seen: u64,
    pub requests: u64,
    pub aligned_requests: u64,
    pub cache_hits: u64,
    pub cache_misses: u64,
    pub frames_held: usize,
    pub bytes_held: usize,
    pub idle_ms: u64,
    pub last_timing: Option<Timing>,
    /// Due requests replaced by newer ones while they waited (newest wins).
    pub superseded_requests: u64,
    pub has_hindsight: bool,
    /// Cameras that have a hindsight image (from the last request).
    pub hindsight_cameras: Vec<String>,
}
