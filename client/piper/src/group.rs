//! Several arms as one robot (`configs/piper-dual.toml`: 2 × 7 = 14-d state).
//! Opening the buses a config names is `connect`'s job, so this does not
//! depend on the simulator.

use std::time::Duration;

use super::arm::{Arm, ArmError};
use super::bus::CanBus;
use super::clock::Clock;
use super::limits::ARM_DOF;
use super::safety::{Filtered, SafetyError, WatchdogState};

/// Arms driven together: states concatenated, one action split across them.
pub struct ArmGroup<B: CanBus, C: Clock> {
    arms: Vec<Arm<B, C>>,
}

impl<B: CanBus, C: Clock> ArmGroup<B, C> {
    /// The arms in state/action order.
    pub fn new(arms: Vec<Arm<B, C>>) -> Self {
        Self { arms }
    }

    /// The arms, in order.
    pub fn arms(&self) -> &[Arm<B, C>] {
        &self.arms
    }

    /// The arms, mutably.
    pub fn arms_mut(&mut self) -> &mut [Arm<B, C>] {
        &mut self.arms
    }

    /// Length of the state and the action: [`ARM_DOF`] per arm.
    pub fn state_dim(&self) -> usize {
        ARM_DOF * self.arms.len()
    }

    /// Enables every arm; if one fails, every arm an enable was sent to is
    /// disabled again.
    pub fn enable(&mut self) -> Result<(), ArmError> {
        self.enable_until(&|| false).map(|_| ())
    }

    /// [`enable`](Self::enable) that gives up when `stop()` turns true:
    /// `Ok(false)`, after disabling every arm an enable was sent to.
    pub fn enable_until(&mut self, stop: &dyn Fn() -> bool) -> Result<bool, ArmError> {
        for i in 0..self.arms.len() {
            let r = self.arms[i].enable_until(stop);
            if !matches!(r, Ok(true)) {
                for a in self.arms.iter_mut().filter(|a| a.needs_disable()) {
                    if let Err(e) = a.disable() {
                        tracing::error!(arm = a.name(), error = %e, "disabling failed");
                    }
                }
                return r;
            }
        }
        Ok(true)
    }

    /// Every arm's [`Arm::hold_here`], concatenated: a target to command
    /// every cycle to stay where the arms are.
    pub fn hold_here(&mut self) -> Result<Vec<f32>, ArmError> {
        let mut v = Vec::with_capacity(self.state_dim());
        for a in &mut self.arms {
            v.extend_from_slice(&a.hold_here()?);
        }
        Ok(v)
    }

    /// [`Arm::request_hold`] on every arm.
    pub fn request_hold(&mut self) {
        self.arms.iter_mut().for_each(Arm::request_hold);
    }

    /// The arms' states concatenated in config order.
    pub fn state(&self) -> Result<Vec<f32>, ArmError> {
        let mut v = Vec::with_capacity(self.state_dim());
        for a in &self.arms {
            v.extend_from_slice(&a.state()?);
        }
        Ok(v)
    }

    /// Splits a `7 × n` action into per-arm commands.
    pub fn command(&mut self, action: &[f32]) -> Result<Vec<Filtered>, ArmError> {
        if action.len() != self.state_dim() {
            return Err(ArmError::Safety {
                arm: "all".into(),
                source: SafetyError::WrongLength {
                    got: action.len(),
                    want: self.state_dim(),
                },
            });
        }
        self.arms
            .iter_mut()
            .zip(action.chunks(ARM_DOF))
            .map(|(a, chunk)| a.command(chunk))
            .collect()
    }

    /// [`Arm::tick`] on every arm, in order; stops at the first error.
    pub fn tick(&mut self) -> Result<Vec<WatchdogState>, ArmError> {
        self.arms.iter_mut().map(Arm::tick).collect()
    }

    /// Shuts every arm down even if one fails; reports the first failure.
    pub fn shutdown(&mut self, settle: Duration) -> Result<(), ArmError> {
        let mut first = None;
        for a in &mut self.arms {
            if let Err(e) = a.shutdown(settle) {
                tracing::error!(arm = a.name(), error = %e, "shutdown failed");
                first.get_or_insert(e);
            }
        }
        first.map_or(Ok(()), Err)
    }
}
