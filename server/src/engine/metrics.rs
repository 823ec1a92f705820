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
use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Stage {
    queue,
    preprocess,
    vision,
    prefix,
    denoise,
    total,
}

#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Transport {
    grpc,
    zenoh,
    openpi,
    http,
    engine,
}

impl Transport {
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

#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum Outcome {
    ok,
    invalid_argument,
    not_found,
    failed_precondition,
    resource_exhausted,
    unavailable,
    internal,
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

#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq, EncodeLabelValue)]
#[allow(non_camel_case_types)]
pub enum CacheResult {
    hit,
    miss,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabel {
    pub stage: Stage,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct TransportLabel {
    pub transport: Transport,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabel {
    pub transport: Transport,
    pub code: Outcome,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CacheLabel {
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

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct OffsetLabel {
    pub kind: OffsetKind,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct AlignedLabel {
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

/// One completed chunk or transport round trip, for the dashboard.
#[derive(Debug, Clone)]
pub enum Event {
    Chunk {
        at: Instant,
        timing: Timing,
        cache: CacheReport,
    },
    Request {
        at: Instant,
        transport: Transport,
        round_trip_ms: Option<f64>,
        ok: bool,
    },
    Gauges {
        at: Instant,
        sessions: i64,
        queue_depth: i64,
    },
}

impl Event {
    pub fn at(&self) -> Instant {
        match self {
            Self::Chunk { at, .. } | Self::Request { at, .. } | Self::Gauges { at, .. } => *at,
        }
    }
}

/// Events of the last `keep` (bounded in count too).
pub struct Recent {
    events: Mutex<VecDeque<Event>>,
    cap: usize,
    keep: Duration,
}

impl Recent {
    fn push(&self, e: Event) {
        let mut q = self.events.lock().unwrap_or_else(|p| p.into_inner());
        let now = e.at();
        while q.len() >= self.cap
            || q.front()
                .is_some_and(|f| now.duration_since(f.at()) > self.keep)
        {
            q.pop_front();
        }
        q.push_back(e);
    }

    pub fn snapshot(&self) -> Vec<Event> {
        self.events
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .cloned()
            .collect()
    }
}

pub struct Metrics {
    pub registry: Registry,
    pub stage: Family<StageLabel, Histogram, fn() -> Histogram>,
    pub round_trip: Family<TransportLabel, Histogram, fn() -> Histogram>,
    pub requests: Family<RequestLabel, Counter>,
    pub chunks: Family<AlignedLabel, Counter>,
    pub cache_frames: Family<CacheLabel, Counter>,
    pub cache_pairs: Family<CacheLabel, Counter>,
    pub observations: Counter,
    pub dropped_client_gone: Counter,
    pub overloaded: Counter,
    pub superseded: Counter,
    pub sessions: Gauge,
    pub queue_depth: Gauge,
    pub batch_size: Histogram,
    pub last_batch_size: Gauge,
    pub openpi_steps_per_request: Gauge,
    pub openpi_history: Family<OffsetLabel, Gauge>,
    pub recent: Recent,
    pub started: Instant,
    pub started_unix_ms: u128,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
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
            sessions: Gauge::default(),
            queue_depth: Gauge::default(),
            batch_size: batch_histogram(),
            last_batch_size: Gauge::default(),
            openpi_steps_per_request: Gauge::default(),
            openpi_history: Family::default(),
            recent: Recent {
                events: Mutex::new(VecDeque::new()),
                cap: 100_000,
                keep: Duration::from_secs(900),
            },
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
