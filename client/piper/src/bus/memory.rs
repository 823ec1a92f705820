//! An in-process CAN bus: a cloneable hub; every endpoint receives the frames
//! the *other* endpoints send (like a real bus, no self-reception).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use super::{BusError, CanBus};
use crate::frame::CanFrame;

/// Per-endpoint receive queue bound, like a socket receive buffer: a reader
/// that stops reading loses new frames instead of growing without bound.
pub const DEFAULT_QUEUE_FRAMES: usize = 16_384;

struct Queue {
    frames: Mutex<VecDeque<CanFrame>>,
    ready: Condvar,
    capacity: usize,
    dropped: AtomicU64,
}

impl Queue {
    fn push(&self, f: CanFrame) {
        let mut q = lock(&self.frames);
        if q.len() >= self.capacity {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        q.push_back(f);
        self.ready.notify_one();
    }
}

// A poisoned lock only means another endpoint panicked mid-push; the queue
// itself is still a valid VecDeque, so keep going.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

#[derive(Default)]
struct Members {
    next_id: u64,
    endpoints: Vec<(u64, Weak<Queue>)>,
}

/// The bus itself. Clone it freely; all clones are the same bus.
#[derive(Clone, Default)]
pub struct MemoryHub {
    members: Arc<Mutex<Members>>,
}

impl MemoryHub {
    /// A bus with no endpoints yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// A new node on the bus.
    pub fn endpoint(&self) -> MemoryBus {
        self.endpoint_with_capacity(DEFAULT_QUEUE_FRAMES)
    }

    /// A new node whose receive queue holds at most `capacity` frames (at least 1).
    pub fn endpoint_with_capacity(&self, capacity: usize) -> MemoryBus {
        let queue = Arc::new(Queue {
            frames: Mutex::new(VecDeque::new()),
            ready: Condvar::new(),
            capacity: capacity.max(1),
            dropped: AtomicU64::new(0),
        });
        let mut m = lock(&self.members);
        let id = m.next_id;
        m.next_id += 1;
        m.endpoints.push((id, Arc::downgrade(&queue)));
        MemoryBus {
            hub: self.clone(),
            id,
            queue,
        }
    }
}

/// One node of a [`MemoryHub`].
pub struct MemoryBus {
    hub: MemoryHub,
    id: u64,
    queue: Arc<Queue>,
}

impl MemoryBus {
    /// Frames lost because this endpoint's queue was full.
    pub fn dropped(&self) -> u64 {
        self.queue.dropped.load(Ordering::Relaxed)
    }

    /// Frames waiting to be read.
    pub fn pending(&self) -> usize {
        lock(&self.queue.frames).len()
    }
}

impl CanBus for MemoryBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let mut m = lock(&self.hub.members);
        m.endpoints.retain(|(_, w)| w.strong_count() > 0);
        for (id, w) in &m.endpoints {
            if *id != self.id {
                if let Some(q) = w.upgrade() {
                    q.push(*frame);
                }
            }
        }
        Ok(())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let deadline = Instant::now().checked_add(timeout);
        let mut q = lock(&self.queue.frames);
        loop {
            if let Some(f) = q.pop_front() {
                return Ok(Some(f));
            }
            let left = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::from_secs(3600),
            };
            if left.is_zero() {
                return Ok(None);
            }
            q = self
                .queue
                .ready
                .wait_timeout(q, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(id: u16) -> CanFrame {
        CanFrame::new(id, &[id as u8; 8]).unwrap()
    }

    #[test]
    fn every_other_endpoint_sees_a_frame_once() {
        let hub = MemoryHub::new();
        let (mut a, mut b, mut c) = (hub.endpoint(), hub.endpoint(), hub.clone().endpoint());
        a.send(&f(0x101)).unwrap();
        b.send(&f(0x102)).unwrap();
        assert_eq!(a.recv_timeout(Duration::ZERO).unwrap(), Some(f(0x102)));
        assert_eq!(
            a.recv_timeout(Duration::ZERO).unwrap(),
            None,
            "no self-reception"
        );
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap(), Some(f(0x101)));
        assert_eq!(c.recv_timeout(Duration::ZERO).unwrap(), Some(f(0x101)));
        assert_eq!(c.recv_timeout(Duration::ZERO).unwrap(), Some(f(0x102)));
        assert_eq!(c.recv_timeout(Duration::ZERO).unwrap(), None);
    }

    #[test]
    fn a_full_queue_drops_and_counts() {
        let hub = MemoryHub::new();
        let mut tx = hub.endpoint();
        let rx = hub.endpoint_with_capacity(2);
        for i in 0..5 {
            tx.send(&f(i)).unwrap();
        }
        assert_eq!(rx.pending(), 2);
        assert_eq!(rx.dropped(), 3);
    }

    #[test]
    fn dropped_endpoints_leave_the_hub() {
        let hub = MemoryHub::new();
        let mut a = hub.endpoint();
        drop(hub.endpoint());
        a.send(&f(1)).unwrap();
        assert_eq!(lock(&hub.members).endpoints.len(), 1);
    }

    #[test]
    fn recv_wakes_up_for_a_frame_from_another_thread() {
        let hub = MemoryHub::new();
        let mut rx = hub.endpoint();
        let mut tx = hub.endpoint();
        let t = std::thread::spawn(move || tx.send(&f(7)));
        // Generous timeout: only an upper bound, the frame normally arrives at once.
        assert_eq!(
            rx.recv_timeout(Duration::from_secs(10)).unwrap(),
            Some(f(7))
        );
        t.join().unwrap().unwrap();
    }
}
