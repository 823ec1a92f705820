//! Injected time. The arm layer asks a `Clock` for "now" and to wait, so the
//! same code runs against the wall clock on hardware and in lock-step with
//! the simulated arm in tests (see `twin::TwinClock`).

use std::time::{Duration, Instant};

/// A source of time that can also wait.
pub trait Clock: Send {
    /// Monotonic time since an arbitrary, fixed origin.
    fn now(&self) -> Duration;
    /// Waits `d` (on a simulated clock: advances the simulation by `d`).
    fn sleep(&mut self, d: Duration);
}

/// The wall clock.
#[derive(Clone, Debug)]
pub struct SystemClock {
    origin: Instant,
}

impl SystemClock {
    /// A clock whose origin is now.
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }

    fn sleep(&mut self, d: Duration) {
        std::thread::sleep(d);
    }
}
