//! The live dashboard's data: the engine's recent events aggregated into
//! time bins (percentiles per stage, rates, cache hit rate, batch size,
//! gauges).

use crate::engine::metrics::{Event, Metrics};
use serde_json::{json, Value};
use std::time::{Duration, Instant};

/// Bins a window into `bins` slots ending now.
struct Binning {
    now: Instant,
    window: Duration,
    bin: Duration,
    bins: usize,
}

impl Binning {
    fn new(window_s: f64) -> Self {
        let window_s = window_s.clamp(10.0, 900.0);
        // ~150 bins whatever the window: enough resolution, small payload.
        let bin_s = (window_s / 150.0).max(1.0).round();
        let bins = (window_s / bin_s).ceil() as usize;
        Self {
            now: Instant::now(),
            window: Duration::from_secs_f64(bins as f64 * bin_s),
            bin: Duration::from_secs_f64(bin_s),
            bins,
        }
    }

    fn index(&self, at: Instant) -> Option<usize> {
        let age = self.now.checked_duration_since(at)?;
        if age >= self.window {
            return None;
        }
        Some(self.bins - 1 - (age.as_secs_f64() / self.bin.as_secs_f64()) as usize)
    }
}

/// The `q` quantile (0..1) of unsorted samples, nearest-rank.
pub fn quantile(samples: &mut [f64], q: f64) -> Option<f64> {
    if samples.is_empty() {
        return None;
    }
    samples.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * samples.len() as f64).ceil() as usize).clamp(1, samples.len());
    Some(samples[rank - 1])
}

const STAGES: [&str; 7] = [
    "total",
    "queue",
    "preprocess",
    "vision",
    "prefix",
    "denoise",
    "round_trip",
];

/// The `series`, `totals` and timing fields of `/api/dashboard`.
pub fn aggregate(metrics: &Metrics, window_s: f64) -> Value {
    let b = Binning::new(window_s);
    let n = b.bins;
    let mut lat: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); n]; STAGES.len()];
    let mut requests = vec![0u64; n];
    let mut errors = vec![0u64; n];
    let mut hits = vec![0u64; n];
    let mut misses = vec![0u64; n];
    let mut batch: Vec<Vec<f64>> = vec![Vec::new(); n];
    let mut sessions: Vec<Option<i64>> = vec![None; n];
    let mut queue: Vec<Option<i64>> = vec![None; n];
    let (mut total_req, mut total_err, mut total_hit, mut total_miss) = (0u64, 0u64, 0u64, 0u64);
    for e in metrics.recent.snapshot() {
        match &e {
            Event::Request { ok, .. } => {
                total_req += 1;
                total_err += u64::from(!ok);
            }
            Event::Chunk { cache, .. } => {
                total_hit += cache.frames_reused as u64;
                total_miss += cache.frames_computed as u64;
            }
            Event::Gauges { .. } => {}
        }
        let Some(i) = b.index(e.at()) else { continue };
        match e {
            Event::Chunk { timing, cache, .. } => {
                for (s, v) in [
                    timing.total_ms,
                    timing.queue_ms,
                    timing.preprocess_ms,
                    timing.vision_ms,
                    timing.prefix_ms,
                    timing.denoise_ms,
                ]
                .into_iter()
                .enumerate()
                {
                    lat[s][i].push(v);
                }
                hits[i] += cache.frames_reused as u64;
                misses[i] += cache.frames_computed as u64;
                batch[i].push(timing.batch_size as f64);
            }
            Event::Request {
                round_trip_ms, ok, ..
            } => {
                requests[i] += 1;
                errors[i] += u64::from(!ok);
                if let Some(rt) = round_trip_ms {
                    lat[6][i].push(rt);
                }
            }
            Event::Gauges {
                sessions: s,
                queue_depth: q,
                ..
            } => {
                sessions[i] = Some(s);
                queue[i] = Some(q);
            }
        }
    }
    let bin_s = b.bin.as_secs_f64();
    let now_ms = metrics.started_unix_ms as f64 + metrics.started.elapsed().as_secs_f64() * 1e3;
    let t_ms: Vec<f64> = (0..n)
        .map(|i| (now_ms - (n - 1 - i) as f64 * bin_s * 1e3).round())
        .collect();
    let mut latency = serde_json::Map::new();
    for (s, name) in STAGES.iter().enumerate() {
        let mut p =
            |q: f64| -> Vec<Option<f64>> { lat[s].iter_mut().map(|v| quantile(v, q)).collect() };
        latency.insert(
            name.to_string(),
            json!({"p50": p(0.5), "p95": p(0.95), "p99": p(0.99)}),
        );
    }
    let rate = |v: &[u64]| -> Vec<f64> { v.iter().map(|&c| c as f64 / bin_s).collect() };
    let hit_rate: Vec<Option<f64>> = hits
        .iter()
        .zip(&misses)
        .map(|(&h, &m)| (h + m > 0).then(|| h as f64 / (h + m) as f64))
        .collect();
    let batch_mean: Vec<Option<f64>> = batch
        .iter()
        .map(|v| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64))
        .collect();
    json!({
        "window_s": b.window.as_secs_f64(),
        "bin_s": bin_s,
        "series": {
            "t_ms": t_ms,
            "latency_ms": latency,
            "requests_per_s": rate(&requests),
            "errors_per_s": rate(&errors),
            "cache_hit_rate": hit_rate,
            "batch_size": batch_mean,
            "sessions": sessions,
            "queue_depth": queue,
        },
        "totals": {
            "requests": total_req,
            "errors": total_err,
            "cache_hits": total_hit,
            "cache_misses": total_miss,
            "observations": metrics.observations.get(),
        },
        "uptime_s": metrics.started.elapsed().as_secs_f64(),
        "now_ms": now_ms.round(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{CacheReport, Timing, Transport};

    #[test]
    fn quantiles() {
        let mut v = vec![5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(quantile(&mut v, 0.5), Some(3.0));
        assert_eq!(quantile(&mut v, 0.99), Some(5.0));
        assert_eq!(quantile(&mut [], 0.5), None);
    }

    #[test]
    fn series_have_equal_lengths_and_count_events() {
        let m = Metrics::new();
        for i in 0..10 {
            m.record_chunk(
                &Timing {
                    total_ms: i as f64,
                    batch_size: 2,
                    ..Timing::default()
                },
                &CacheReport {
                    frames_reused: 6,
                    frames_computed: 3,
                    ..CacheReport::default()
                },
                true,
            );
            m.record_request(Transport::grpc, None, Some(Duration::from_millis(i)));
        }
        m.sample_gauges();
        let v = aggregate(&m, 60.0);
        let n = v["series"]["t_ms"].as_array().unwrap().len();
        for key in [
            "requests_per_s",
            "cache_hit_rate",
            "batch_size",
            "sessions",
            "queue_depth",
        ] {
            assert_eq!(v["series"][key].as_array().unwrap().len(), n, "{key}");
        }
        assert_eq!(v["totals"]["requests"], 10);
        assert_eq!(v["totals"]["cache_hits"], 60);
        let last = |k: &str| v["series"][k].as_array().unwrap()[n - 1].clone();
        assert_eq!(last("batch_size"), json!(2.0));
        assert!((last("cache_hit_rate").as_f64().unwrap() - 6.0 / 9.0).abs() < 1e-9);
        assert_eq!(v["series"]["latency_ms"]["total"]["p50"][n - 1], json!(4.0));
        assert_eq!(
            v["series"]["latency_ms"]["round_trip"]["p99"][n - 1],
            json!(9.0)
        );
    }
}
