//! A last line of defence for the arms: whatever ends the code that drives
//! them — a normal return, an early `?`, a panic in a policy link or a
//! camera — dropping the guard holds the measured pose and then disables
//! every arm that may still hold torque.

use std::ops::{Deref, DerefMut};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

use super::bus::CanBus;
use super::clock::Clock;
use super::group::ArmGroup;

/// Owns an [`ArmGroup`] (reachable through `Deref`) and shuts down, on drop,
/// every arm that still [`needs_disable`](crate::Arm::needs_disable).
pub struct ArmGuard<B: CanBus, C: Clock> {
    arms: ArmGroup<B, C>,
    settle: Duration,
}

impl<B: CanBus, C: Clock> ArmGuard<B, C> {
    /// On drop: the measured pose for `settle`, then `DisableArm(7)`.
    pub fn new(arms: ArmGroup<B, C>, settle: Duration) -> Self {
        Self { arms, settle }
    }
}

impl<B: CanBus, C: Clock> Deref for ArmGuard<B, C> {
    type Target = ArmGroup<B, C>;

    fn deref(&self) -> &Self::Target {
        &self.arms
    }
}

impl<B: CanBus, C: Clock> DerefMut for ArmGuard<B, C> {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.arms
    }
}

impl<B: CanBus, C: Clock> Drop for ArmGuard<B, C> {
    fn drop(&mut self) {
        let settle = self.settle;
        for a in self.arms.arms_mut() {
            if !a.needs_disable() {
                continue;
            }
            tracing::warn!(
                arm = a.name(),
                panicking = std::thread::panicking(),
                "the control code ended without disabling: holding, then disabling"
            );
            // A second panic while unwinding would abort before the disable.
            match catch_unwind(AssertUnwindSafe(|| a.shutdown(settle))) {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::error!(arm = a.name(), error = %e, "disabling failed"),
                Err(_) => tracing::error!(arm = a.name(), "disabling panicked"),
            }
        }
    }
}
