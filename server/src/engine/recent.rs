//! The dashboard's window of recent events: a ring of packed records
//! (48 bytes each instead of the 88 of an [`Event`]) allocated and written
//! in full when the engine starts, so the window's memory is all there from
//! the first request and a process's resident set stays flat while it
//! fills.

use super::metrics::Transport;
use super::types::{CacheReport, Timing};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One completed chunk or transport round trip, for the dashboard.
#[derive(Debug, Clone)]
pub enum Event {
    /// A chunk the model finished.
    Chunk {
        /// When it finished.
        at: Instant,
        /// Its stage times.
        timing: Timing,
        /// What the caches saved for it.
        cache: CacheReport,
    },
    /// A request as a transport answered it.
    Request {
        /// When it was answered.
        at: Instant,
        /// The transport that served it.
        transport: Transport,
        /// Arrival to response in ms; `None` when no chunk was returned.
        round_trip_ms: Option<f64>,
        /// Whether it ended without an error.
        ok: bool,
    },
    /// A periodic sample of the gauges.
    Gauges {
        /// When it was taken.
        at: Instant,
        /// Open sessions.
        sessions: i64,
        /// Requests waiting for the model thread.
        queue_depth: i64,
    },
}

impl Event {
    /// When the event happened.
    pub fn at(&self) -> Instant {
        match self {
            Self::Chunk { at, .. } | Self::Request { at, .. } | Self::Gauges { at, .. } => *at,
        }
    }
}

/// Events of the last `keep`, at most `cap` of them (the oldest go first).
pub struct Recent {
    ring: Mutex<Ring>,
    keep: Duration,
    /// Event times are stored as microseconds after this.
    origin: Instant,
}

struct Ring {
    slots: Vec<Packed>,
    /// The oldest event's slot.
    head: usize,
    len: usize,
}

/// One event, packed. Stage times are f32 milliseconds (a dashboard's
/// resolution); counts saturate at their field's width.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Packed {
    at_us: u64,
    /// Chunk: queue, preprocess, vision, prefix, denoise and total ms.
    /// Request: the round trip in ms (NaN: none). Gauges: sessions and
    /// queue depth.
    values: [f32; 6],
    /// Chunk: requests in the model call.
    batch: u32,
    /// Chunk: frames reused and computed, pairs reused and computed.
    cache: [u16; 4],
    kind: Kind,
    transport: Transport,
    ok: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Chunk,
    Request,
    Gauges,
}

impl Packed {
    const EMPTY: Self = Self {
        at_us: 0,
        values: [0.0; 6],
        batch: 0,
        cache: [0; 4],
        kind: Kind::Gauges,
        transport: Transport::engine,
        ok: true,
    };

    fn pack(e: &Event, at_us: u64) -> Self {
        let count = |v: u32| v.min(u16::MAX as u32) as u16;
        let mut p = Self {
            at_us,
            ..Self::EMPTY
        };
        match e {
            Event::Chunk {
                timing: t,
                cache: c,
                ..
            } => {
                p.kind = Kind::Chunk;
                p.values = [
                    t.queue_ms,
                    t.preprocess_ms,
                    t.vision_ms,
                    t.prefix_ms,
                    t.denoise_ms,
                    t.total_ms,
                ]
                .map(|v| v as f32);
                p.batch = t.batch_size;
                p.cache = [
                    count(c.frames_reused),
                    count(c.frames_computed),
                    count(c.pairs_reused),
                    count(c.pairs_computed),
                ];
            }
            Event::Request {
                transport,
                round_trip_ms,
                ok,
                ..
            } => {
                p.kind = Kind::Request;
                p.values[0] = round_trip_ms.map_or(f32::NAN, |v| v as f32);
                p.transport = *transport;
                p.ok = *ok;
            }
            Event::Gauges {
                sessions,
                queue_depth,
                ..
            } => {
                p.values[0] = *sessions as f32;
                p.values[1] = *queue_depth as f32;
            }
        }
        p
    }

    fn unpack(&self, origin: Instant) -> Event {
        let at = origin + Duration::from_micros(self.at_us);
        let v = self.values.map(f64::from);
        match self.kind {
            Kind::Chunk => Event::Chunk {
                at,
                timing: Timing {
                    queue_ms: v[0],
                    preprocess_ms: v[1],
                    vision_ms: v[2],
                    prefix_ms: v[3],
                    denoise_ms: v[4],
                    total_ms: v[5],
                    batch_size: self.batch,
                },
                cache: CacheReport {
                    frames_reused: self.cache[0].into(),
                    frames_computed: self.cache[1].into(),
                    pairs_reused: self.cache[2].into(),
                    pairs_computed: self.cache[3].into(),
                },
            },
            Kind::Request => Event::Request {
                at,
                transport: self.transport,
                round_trip_ms: (!v[0].is_nan()).then_some(v[0]),
                ok: self.ok,
            },
            Kind::Gauges => Event::Gauges {
                at,
                sessions: v[0] as i64,
                queue_depth: v[1] as i64,
            },
        }
    }
}

impl Recent {
    /// An empty window of `cap` events (at least one) over `keep`.
    pub fn new(cap: usize, keep: Duration) -> Self {
        Self {
            // Every slot written now: the memory is resident from the start.
            ring: Mutex::new(Ring {
                slots: vec![Packed::EMPTY; cap.max(1)],
                head: 0,
                len: 0,
            }),
            keep,
            origin: Instant::now(),
        }
    }

    /// Adds an event, dropping those older than `keep` before it and the
    /// oldest when the window is full.
    pub(super) fn push(&self, e: Event) {
        let now = e.at();
        let at_us = now
            .checked_duration_since(self.origin)
            .map_or(0, |d| d.as_micros() as u64);
        let keep_us = self.keep.as_micros() as u64;
        let mut r = self.ring.lock().unwrap_or_else(|p| p.into_inner());
        let cap = r.slots.len();
        while r.len > 0 && (r.len == cap || at_us.saturating_sub(r.slots[r.head].at_us) > keep_us) {
            r.head = (r.head + 1) % cap;
            r.len -= 1;
        }
        let tail = (r.head + r.len) % cap;
        r.slots[tail] = Packed::pack(&e, at_us);
        r.len += 1;
    }

    /// A copy of the events held, oldest first.
    pub fn snapshot(&self) -> Vec<Event> {
        let r = self.ring.lock().unwrap_or_else(|p| p.into_inner());
        let cap = r.slots.len();
        (0..r.len)
            .map(|i| r.slots[(r.head + i) % cap].unpack(self.origin))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(at: Instant, total_ms: f64) -> Event {
        Event::Chunk {
            at,
            timing: Timing {
                total_ms,
                vision_ms: 1.5,
                batch_size: 3,
                ..Timing::default()
            },
            cache: CacheReport {
                frames_reused: 7,
                frames_computed: 70_000,
                pairs_reused: 2,
                pairs_computed: 1,
            },
        }
    }

    #[test]
    fn events_come_back_as_pushed_within_f32_and_saturated_counts() {
        let w = Recent::new(8, Duration::from_secs(60));
        let t0 = Instant::now();
        w.push(chunk(t0, 12.25));
        w.push(Event::Request {
            at: t0,
            transport: Transport::openpi,
            round_trip_ms: None,
            ok: false,
        });
        w.push(Event::Request {
            at: t0,
            transport: Transport::grpc,
            round_trip_ms: Some(3.5),
            ok: true,
        });
        w.push(Event::Gauges {
            at: t0,
            sessions: 5,
            queue_depth: 2,
        });
        let got = w.snapshot();
        assert_eq!(got.len(), 4);
        match &got[0] {
            Event::Chunk { timing, cache, at } => {
                assert_eq!(
                    (timing.total_ms, timing.vision_ms, timing.batch_size),
                    (12.25, 1.5, 3)
                );
                assert_eq!(cache.frames_reused, 7);
                assert_eq!(cache.frames_computed, u16::MAX as u32, "saturated");
                assert_eq!((cache.pairs_reused, cache.pairs_computed), (2, 1));
                assert!(at.duration_since(t0) < Duration::from_micros(1));
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            got[1],
            Event::Request {
                transport: Transport::openpi,
                round_trip_ms: None,
                ok: false,
                ..
            }
        ));
        assert!(matches!(
            got[2],
            Event::Request { transport: Transport::grpc, round_trip_ms: Some(v), ok: true, .. } if v == 3.5
        ));
        assert!(matches!(
            got[3],
            Event::Gauges {
                sessions: 5,
                queue_depth: 2,
                ..
            }
        ));
    }

    #[test]
    fn the_window_drops_the_oldest_by_count_and_by_age() {
        let w = Recent::new(3, Duration::from_secs(10));
        let t0 = Instant::now();
        for i in 0..5 {
            w.push(chunk(t0 + Duration::from_millis(i), i as f64));
        }
        let totals = |w: &Recent| -> Vec<f64> {
            w.snapshot()
                .iter()
                .map(|e| match e {
                    Event::Chunk { timing, .. } => timing.total_ms,
                    _ => -1.0,
                })
                .collect()
        };
        assert_eq!(totals(&w), [2.0, 3.0, 4.0]);
        // 11 s later everything before it is out of the window.
        w.push(chunk(t0 + Duration::from_secs(11), 9.0));
        assert_eq!(totals(&w), [9.0]);
    }

    #[test]
    fn a_packed_event_is_smaller_than_an_event() {
        assert_eq!(std::mem::size_of::<Packed>(), 48);
        assert!(std::mem::size_of::<Event>() >= 88);
    }
}
