//! Metrics hooks: a Prometheus registry owned by the engine (no process
//! globals, so several servers in one test process stay apart) and a
//! bounded window of recent requests for the live dashboard.
//!
//! Names share the `fibvla_` prefix and carry their unit; labels have
//! bounded cardinality (stages, transports, error codes — never session ids).

use super::error::ErrorCode;
use super::types::{CacheReport, Timing};
use prometheus_client::encoding::{EncodeLabelSet, EncodeLabelValue};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub use super::recent::{Event, Recent};

/// The `stage` label of `fibvla_stage_duration_seconds`: one per stage
/// field of [`Timing`].
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Stage {
    /// Waiting in the model queue.
    queue,
    /// Preparing the observation's frames and state.
    preprocess,
    /// The vision encoder.
    vision,
    /// The model's prefix pass.
    prefix,
    /// The flow-matching denoising steps.
    denoise,
    /// From arrival at the engine to the finished chunk.
    total,
}

/// The `transport` label: which front end served a request.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Transport {
    /// The gRPC service.
    grpc,
    /// The Zenoh transport.
    zenoh,
    /// The openpi-compatible websocket server.
    openpi,
    /// The HTTP API.
    http,
    /// The engine called directly (no transport).
    engine,
}

impl Transport {
    /// The label's value.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::grpc => "grpc",
            Self::zenoh => "zenoh",
            Self::openpi => "openpi",
            Self::http => "http",
            Self::engine => "engine",
        }
    }
}

/// The `code` label of `fibvla_requests`: `ok` or the [`ErrorCode`]'s name.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Outcome {
    /// Answered without an error.
    ok,
    /// [`ErrorCode::InvalidArgument`].
    invalid_argument,
    /// [`ErrorCode::NotFound`].
    not_found,
    /// [`ErrorCode::FailedPrecondition`].
    failed_precondition,
    /// [`ErrorCode::ResourceExhausted`].
    resource_exhausted,
    /// [`ErrorCode::Unavailable`].
    unavailable,
    /// [`ErrorCode::Internal`].
    internal,
    /// A missing or refused credential (no [`ErrorCode`] of the engine's).
    unauthenticated,
}

impl From<ErrorCode> for Outcome {
    fn from(c: ErrorCode) -> Self {
        match c {
            ErrorCode::InvalidArgument => Self::invalid_argument,
            ErrorCode::NotFound => Self::not_found,
            ErrorCode::FailedPrecondition => Self::failed_precondition,
            ErrorCode::ResourceExhausted => Self::resource_exhausted,
            ErrorCode::Unavailable => Self::unavailable,
            ErrorCode::Internal => Self::internal,
        }
    }
}

/// The `result` label of the cache counters.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum CacheResult {
    /// Reused from the cache.
    hit,
    /// Computed for the request.
    miss,
}

/// Labels of `fibvla_stage_duration_seconds`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabel {
    /// The inference stage.
    pub stage: Stage,
}

/// Labels of `fibvla_transport_round_trip_seconds`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct TransportLabel {
    /// The transport that measured the round trip.
    pub transport: Transport,
}

/// Labels of `fibvla_requests`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabel {
    /// The transport that served the request.
    pub transport: Transport,
    /// How the request ended.
    pub code: Outcome,
}

/// Labels of `fibvla_cache_frames` and `fibvla_cache_pairs`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CacheLabel {
    /// Whether the work was reused or computed.
    pub result: CacheResult,
}

/// What `fibvla_openpi_history_offsets` counts (see `temporal::sparse`).
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum OffsetKind {
    /// The model's offsets K'.
    model,
    /// Offsets an openpi client's frames fill exactly.
    exact,
    /// Different frames the offsets resolve to.
    distinct_frames,
}

/// Labels of `fibvla_openpi_history_offsets`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct OffsetLabel {
    /// What the gauge counts.
    pub kind: OffsetKind,
}

/// Which way a handoff went.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Direction {
    /// Handed to another replica.
    exported,
    /// Taken over from another replica.
    imported,
}

/// Labels of the `fibvla_handoff_*` counters.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct HandoffLabel {
    /// Which way.
    pub direction: Direction,
}

impl Metrics {
    /// Counts one session moved `direction` with `bytes` of state.
    pub fn record_handoff(&self, direction: Direction, bytes: usize) {
        let label = HandoffLabel { direction };
        self.handoff_sessions.get_or_create(&label).inc();
        self.handoff_bytes
            .get_or_create(&label)
            .inc_by(bytes as u64);
    }
}

/// Labels of `fibvla_chunks`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct AlignedLabel {
    /// `"true"` or `"false"`: whether the chunk's step was a scheduled one.
    pub aligned: String,
}

/// Latency buckets: 50 µs to 20 s, about three per decade.
pub fn latency_buckets() -> Vec<f64> {
    vec![
        5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5,
        5.0, 10.0, 20.0,
    ]
}

fn latency_histogram() -> Histogram {
    Histogram::new(latency_buckets())
}

fn batch_histogram() -> Histogram {
    Histogram::new([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])
}

/// Events the dashboard's window holds at most: every streamed observation
/// is one, so a busy server fills it in minutes; its memory (48 bytes an
/// event) is taken at start.
pub const RECENT_EVENTS: usize = 100_000;

/// The engine's metrics: the Prometheus registry and the handles the engine
/// and transports update, registered by [`Metrics::new`] under the names
/// below.
pub struct Metrics {
    /// The registry [`Metrics::render`] encodes.
    pub registry: Registry,
    /// `fibvla_stage_duration_seconds`: seconds per request in each stage.
    pub stage: Family<StageLabel, Histogram, fn() -> Histogram>,
    /// `fibvla_transport_round_trip_seconds`: request to response, per transport.
    pub round_trip: Family<TransportLabel, Histogram, fn() -> Histogram>,
    /// `fibvla_requests_total`: requests by transport and outcome.
    pub requests: Family<RequestLabel, Counter>,
    /// `fibvla_chunks_total`: chunks produced, by alignment.
    pub chunks: Family<AlignedLabel, Counter>,
    /// `fibvla_cache_frames_total`: sampled frames reused or computed.
    pub cache_frames: Family<CacheLabel, Counter>,
    /// `fibvla_cache_pairs_total`: CTE motion masks reused or computed.
    pub cache_pairs: Family<CacheLabel, Counter>,
    /// `fibvla_observations_total`: observations ingested.
    pub observations: Counter,
    /// `fibvla_dropped_client_gone_total`: queued requests dropped because the
    /// client went away.
    pub dropped_client_gone: Counter,
    /// `fibvla_overloaded_total`: requests refused because the model queue was
    /// full.
    pub overloaded: Counter,
    /// `fibvla_superseded_total`: streaming requests replaced by a newer one of
    /// their session while they waited.
    pub superseded: Counter,
    /// `fibvla_handoff_sessions_total`: sessions handed to another replica
    /// (`direction="exported"`) or taken over from one (`"imported"`).
    pub handoff_sessions: Family<HandoffLabel, Counter>,
    /// `fibvla_handoff_bytes_total`: encoded session state moved, by direction.
    pub handoff_bytes: Family<HandoffLabel, Counter>,
    /// `fibvla_handoff_seconds`: per session handed off, from holding it still
    /// to the importer's answer.
    pub handoff_seconds: Histogram,
    /// `fibvla_sessions`: open sessions.
    pub sessions: Gauge,
    /// `fibvla_queue_depth`: requests waiting for the model thread.
    pub queue_depth: Gauge,
    /// `fibvla_batch_size`: requests per model call.
    pub batch_size: Histogram,
    /// `fibvla_last_batch_size`: requests in the latest model call.
    pub last_batch_size: Gauge,
    /// `fibvla_openpi_steps_per_request`: control steps an openpi client
    /// executes between two requests.
    pub openpi_steps_per_request: Gauge,
    /// `fibvla_openpi_history_offsets`: what an openpi client's frames give the
    /// history, by [`OffsetKind`].
    pub openpi_history: Family<OffsetLabel, Gauge>,
    /// Recent events for the live dashboard (15 minutes, at most
    /// [`RECENT_EVENTS`]).
    pub recent: Recent,
    /// When the metrics (and so the engine) were created.
    pub started: Instant,
    /// The same moment as Unix time in ms (0 if the clock is before 1970).
    pub started_unix_ms: u128,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Empty metrics with every family registered.
    pub fn new() -> Self {
        let stage = Family::<StageLabel, Histogram, fn() -> Histogram>::new_with_constructor(
            latency_histogram as fn() -> Histogram,
        );
        let round_trip =
            Family::<TransportLabel, Histogram, fn() -> Histogram>::new_with_constructor(
                latency_histogram as fn() -> Histogram,
            );
        let m = Self {
            registry: Registry::default(),
            stage,
            round_trip,
            requests: Family::default(),
            chunks: Family::default(),
            cache_frames: Family::default(),
            cache_pairs: Family::default(),
            observations: Counter::default(),
            dropped_client_gone: Counter::default(),
            overloaded: Counter::default(),
            superseded: Counter::default(),
            handoff_sessions: Family::default(),
            handoff_bytes: Family::default(),
            handoff_seconds: latency_histogram(),
            sessions: Gauge::default(),
            queue_depth: Gauge::default(),
            batch_size: batch_histogram(),
            last_batch_size: Gauge::default(),
            openpi_steps_per_request: Gauge::default(),
            openpi_history: Family::default(),
            recent: Recent::new(RECENT_EVENTS, Duration::from_secs(900)),
            started: Instant::now(),
            started_unix_ms: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_millis()),
        };
        m.register()
    }

    fn register(mut self) -> Self {
        let r = &mut self.registry;
        r.register(
            "fibvla_stage_duration_seconds",
            "Time per request in each inference stage",
            self.stage.clone(),
        );
        r.register(
            "fibvla_transport_round_trip_seconds",
            "Request to response time as each transport measures it",
            self.round_trip.clone(),
        );
        // Counters get the `_total` suffix from the encoder.
        r.register(
            "fibvla_requests",
            "Requests by transport and outcome code",
            self.requests.clone(),
        );
        r.register(
            "fibvla_chunks",
            "Action chunks produced, by whether the step was aligned",
            self.chunks.clone(),
        );
        r.register(
            "fibvla_cache_frames",
            "Sampled frames per request: reused from the cache (hit) or computed (miss)",
            self.cache_frames.clone(),
        );
        r.register(
            "fibvla_cache_pairs",
            "CTE motion masks per request: reused (hit) or computed (miss)",
            self.cache_pairs.clone(),
        );
        r.register(
            "fibvla_observations",
            "Observations ingested",
            self.observations.clone(),
        );
        r.register(
            "fibvla_dropped_client_gone",
            "Queued requests dropped because the client went away",
            self.dropped_client_gone.clone(),
        );
        r.register(
            "fibvla_overloaded",
            "Requests refused because the model queue was full",
            self.overloaded.clone(),
        );
        r.register(
            "fibvla_superseded",
            "Streaming requests replaced by a newer one of their session while they waited (newest wins; per session in /v1/sessions)",
            self.superseded.clone(),
        );
        r.register(
            "fibvla_handoff_sessions",
            "Sessions handed to another replica (exported) or taken over from one (imported)",
            self.handoff_sessions.clone(),
        );
        r.register(
            "fibvla_handoff_bytes",
            "Encoded session state handed off (exported) or taken over (imported)",
            self.handoff_bytes.clone(),
        );
        r.register(
            "fibvla_handoff_seconds",
            "Per session handed off: holding it still, its chunks in flight, the importer's answer",
            self.handoff_seconds.clone(),
        );
        r.register("fibvla_sessions", "Open sessions", self.sessions.clone());
        r.register(
            "fibvla_queue_depth",
            "Requests waiting for the model thread",
            self.queue_depth.clone(),
        );
        r.register(
            "fibvla_batch_size",
            "Requests per model call",
            self.batch_size.clone(),
        );
        r.register(
            "fibvla_last_batch_size",
            "Requests in the latest model call",
            self.last_batch_size.clone(),
        );
        r.register(
            "fibvla_openpi_steps_per_request",
            "Control steps an openpi client executes between two requests",
            self.openpi_steps_per_request.clone(),
        );
        r.register(
            "fibvla_openpi_history_offsets",
            "The model's history offsets, those an openpi client's frames fill exactly, and the frames they resolve to",
            self.openpi_history.clone(),
        );
        self
    }

    /// Publishes what an openpi client's sparse frames give the history.
    pub fn set_openpi_history(&self, m: &crate::temporal::SparseMapping) {
        self.openpi_steps_per_request
            .set(m.steps_per_request as i64);
        for (kind, n) in [
            (OffsetKind::model, m.offsets.len()),
            (OffsetKind::exact, m.exact),
            (OffsetKind::distinct_frames, m.distinct_frames),
        ] {
            self.openpi_history
                .get_or_create(&OffsetLabel { kind })
                .set(n as i64);
        }
    }

    /// Records a completed chunk's stages and cache work.
    pub fn record_chunk(&self, timing: &Timing, cache: &CacheReport, aligned: bool) {
        for (stage, ms) in [
            (Stage::queue, timing.queue_ms),
            (Stage::preprocess, timing.preprocess_ms),
            (Stage::vision, timing.vision_ms),
            (Stage::prefix, timing.prefix_ms),
            (Stage::denoise, timing.denoise_ms),
            (Stage::total, timing.total_ms),
        ] {
            self.stage
                .get_or_create(&StageLabel { stage })
                .observe(ms / 1e3);
        }
        self.chunks
            .get_or_create(&AlignedLabel {
                aligned: aligned.to_string(),
            })
            .inc();
        self.cache_frames
            .get_or_create(&CacheLabel {
                result: CacheResult::hit,
            })
            .inc_by(cache.frames_reused as u64);
        self.cache_frames
            .get_or_create(&CacheLabel {
                result: CacheResult::miss,
            })
            .inc_by(cache.frames_computed as u64);
        self.cache_pairs
            .get_or_create(&CacheLabel {
                result: CacheResult::hit,
            })
            .inc_by(cache.pairs_reused as u64);
        self.cache_pairs
            .get_or_create(&CacheLabel {
                result: CacheResult::miss,
            })
            .inc_by(cache.pairs_computed as u64);
        self.batch_size.observe(timing.batch_size as f64);
        self.last_batch_size.set(timing.batch_size as i64);
        self.recent.push(Event::Chunk {
            at: Instant::now(),
            timing: timing.clone(),
            cache: *cache,
        });
    }

    /// Records one request as a transport saw it. `round_trip` is from the
    /// request's arrival to its response (None for requests that return no
    /// chunk, e.g. a streamed observation with nothing due).
    pub fn record_request(
        &self,
        transport: Transport,
        code: Option<ErrorCode>,
        round_trip: Option<Duration>,
    ) {
        let outcome = code.map_or(Outcome::ok, Outcome::from);
        self.requests
            .get_or_create(&RequestLabel {
                transport,
                code: outcome,
            })
            .inc();
        if let Some(rt) = round_trip {
            self.round_trip
                .get_or_create(&TransportLabel { transport })
                .observe(rt.as_secs_f64());
        }
        self.recent.push(Event::Request {
            at: Instant::now(),
            transport,
            round_trip_ms: round_trip.map(|d| d.as_secs_f64() * 1e3),
            ok: code.is_none(),
        });
    }

    /// A refused credential (counted like an error code).
    pub fn record_unauthenticated(&self, transport: Transport) {
        self.requests
            .get_or_create(&RequestLabel {
                transport,
                code: Outcome::unauthenticated,
            })
            .inc();
    }

    /// Samples the gauges into the recent window (called periodically).
    pub fn sample_gauges(&self) {
        self.recent.push(Event::Gauges {
            at: Instant::now(),
            sessions: self.sessions.get(),
            queue_depth: self.queue_depth.get(),
        });
    }

    /// The registry in the Prometheus/OpenMetrics text format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_every_metric_with_units_and_prefix() {
        let m = Metrics::new();
        m.record_chunk(
            &Timing {
                total_ms: 12.0,
                batch_size: 1,
                ..Timing::default()
            },
            &CacheReport::default(),
            true,
        );
        m.record_request(Transport::grpc, None, Some(Duration::from_millis(13)));
        m.record_request(Transport::grpc, Some(ErrorCode::InvalidArgument), None);
        let text = m.render();
        for name in [
            "fibvla_stage_duration_seconds_bucket{le=\"0.025\",stage=\"total\"} 1",
            "fibvla_transport_round_trip_seconds_count{transport=\"grpc\"} 1",
            "fibvla_requests_total{transport=\"grpc\",code=\"invalid_argument\"} 1",
            "fibvla_chunks_total{aligned=\"true\"} 1",
            "fibvla_sessions 0",
            "fibvla_batch_size_count 1",
        ] {
            assert!(text.contains(name), "missing {name} in\n{text}");
        }
        assert_eq!(m.recent.snapshot().len(), 3);
    }
}
