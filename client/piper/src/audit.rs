//! A second opinion on what reached the wire. `AuditBus` wraps the arm's bus
//! and checks every joint + gripper target the arm layer sends against the
//! safety limits and the per-command step, independently of `SafetyFilter`:
//! the check works on the decoded frames, so a bug anywhere between the
//! policy and the encoder shows up. The tests (unit and end-to-end) run every
//! bridge through it.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use super::bus::{BusError, CanBus};
use super::command::{Command, ENABLE_FLAG};
use super::feedback::Feedback;
use super::frame::CanFrame;
use super::limits::ARM_DOF;
use super::safety::SafetyConfig;
use super::units::{m_to_gripper_units, rad_to_joint_units};

/// Targets are checked in wire units; the filter works in f32 rad, so allow
/// its rounding (a few 0.001° / 0.001 mm).
const TOLERANCE_UNITS: i64 = 3;
/// Violations kept verbatim (all are counted).
const MAX_KEPT: usize = 20;

/// What the audit saw.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AuditReport {
    /// Complete targets (0x155–0x157 + 0x159) sent.
    pub commands: u64,
    /// Every target in send order: J1..J6 in 0.001°, gripper in 0.001 mm.
    pub targets: Vec<[i32; ARM_DOF]>,
    /// Violations found: an axis missing from a target, a value outside the
    /// limits, or a step too far from both the previous target and the measured pose.
    pub violation_count: u64,
    /// The first violations, described.
    pub violations: Vec<String>,
    /// `EnableArm` frames sent (0x471, flag 0x02).
    pub enables_sent: u64,
    /// `DisableArm` frames sent (0x471, other flags).
    pub disables_sent: u64,
    /// The last command frame sent, whatever it was.
    pub last_sent: Option<Command>,
}

/// The checker itself: fed frames in bus order.
pub struct CommandAudit {
    lo: [i64; ARM_DOF],
    hi: [i64; ARM_DOF],
    step: [i64; ARM_DOF],
    pending: [Option<i32>; ARM_DOF],
    previous: Option<[i32; ARM_DOF]>,
    measured: [Option<i32>; ARM_DOF],
    report: AuditReport,
}

impl CommandAudit {
    /// A checker for `cfg`'s limits and steps, converted to wire units.
    pub fn new(cfg: &SafetyConfig) -> Self {
        let joint = |deg: f64| i64::from(rad_to_joint_units(deg.to_radians()));
        let grip = |m: f64| i64::from(m_to_gripper_units(m));
        let mut lo = [0; ARM_DOF];
        let mut hi = [0; ARM_DOF];
        let mut step = [0; ARM_DOF];
        for j in 0..6 {
            lo[j] = joint(cfg.joint_min_deg[j]);
            hi[j] = joint(cfg.joint_max_deg[j]);
            step[j] = joint(cfg.max_joint_step_deg);
        }
        lo[6] = grip(cfg.gripper_min_m);
        hi[6] = grip(cfg.gripper_max_m);
        step[6] = grip(cfg.max_gripper_step_m);
        Self {
            lo,
            hi,
            step,
            pending: [None; ARM_DOF],
            previous: None,
            measured: [None; ARM_DOF],
            report: AuditReport::default(),
        }
    }

    /// What it has seen so far.
    pub fn report(&self) -> &AuditReport {
        &self.report
    }

    fn violation(&mut self, what: String) {
        self.report.violation_count += 1;
        if self.report.violations.len() < MAX_KEPT {
            self.report.violations.push(what);
        }
    }

    /// A frame the host put on the bus.
    pub fn on_sent(&mut self, f: &CanFrame) {
        let Ok(c) = Command::decode(f) else {
            return;
        };
        match c {
            Command::JointCtrl12 { joint_1, joint_2 } => {
                self.pending[0] = Some(joint_1);
                self.pending[1] = Some(joint_2);
            }
            Command::JointCtrl34 { joint_3, joint_4 } => {
                self.pending[2] = Some(joint_3);
                self.pending[3] = Some(joint_4);
            }
            Command::JointCtrl56 { joint_5, joint_6 } => {
                self.pending[4] = Some(joint_5);
                self.pending[5] = Some(joint_6);
            }
            // The arm layer sends the gripper last: it completes a target.
            Command::GripperCtrl(g) => {
                self.pending[6] = Some(g.grippers_angle);
                self.complete_target();
            }
            Command::MotorEnable { enable_flag, .. } if enable_flag == ENABLE_FLAG => {
                self.report.enables_sent += 1
            }
            Command::MotorEnable { .. } => self.report.disables_sent += 1,
            _ => {}
        }
        self.report.last_sent = Some(c);
    }

    fn complete_target(&mut self) {
        let n = self.report.commands;
        self.report.commands += 1;
        let mut t = [0i32; ARM_DOF];
        for (i, v) in self.pending.iter().enumerate() {
            match v {
                Some(v) => t[i] = *v,
                None => {
                    self.violation(format!("command {n}: axis {i} was never sent"));
                    return;
                }
            }
        }
        for (i, &v) in t.iter().enumerate() {
            let v = i64::from(v);
            if v < self.lo[i] - TOLERANCE_UNITS || v > self.hi[i] + TOLERANCE_UNITS {
                self.violation(format!(
                    "command {n}: axis {i} = {v} outside [{}, {}]",
                    self.lo[i], self.hi[i]
                ));
            }
        }
        // One step from the previous target, or from the measured pose (the
        // arm layer restarts there when it holds, resumes or shuts down).
        let within = |from: &[Option<i32>; ARM_DOF]| {
            (0..ARM_DOF).all(|i| {
                from[i].is_some_and(|f| {
                    (i64::from(t[i]) - i64::from(f)).abs() <= self.step[i] + TOLERANCE_UNITS
                })
            })
        };
        let prev = self.previous.map(|p| p.map(Some));
        let ok = prev.as_ref().is_some_and(within) || within(&self.measured);
        if !ok {
            self.violation(format!(
                "command {n}: {t:?} is more than one step from the previous {:?} and the measured {:?}",
                self.previous, self.measured
            ));
        }
        self.previous = Some(t);
        self.report.targets.push(t);
    }

    /// A frame the host received (feedback gives the measured pose).
    pub fn on_received(&mut self, f: &CanFrame) {
        match Feedback::decode(f) {
            Ok(Feedback::Joint12 { joint_1, joint_2 }) => {
                self.measured[0] = Some(joint_1);
                self.measured[1] = Some(joint_2);
            }
            Ok(Feedback::Joint34 { joint_3, joint_4 }) => {
                self.measured[2] = Some(joint_3);
                self.measured[3] = Some(joint_4);
            }
            Ok(Feedback::Joint56 { joint_5, joint_6 }) => {
                self.measured[4] = Some(joint_5);
                self.measured[5] = Some(joint_6);
            }
            Ok(Feedback::Gripper(g)) => self.measured[6] = Some(g.grippers_angle),
            _ => {}
        }
    }
}

/// Shared view of an [`AuditBus`]'s findings.
#[derive(Clone)]
pub struct AuditHandle(Arc<Mutex<CommandAudit>>);

impl AuditHandle {
    fn lock(&self) -> MutexGuard<'_, CommandAudit> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A copy of the findings so far.
    pub fn report(&self) -> AuditReport {
        self.lock().report().clone()
    }
}

/// A bus that audits what passes through it.
pub struct AuditBus<B: CanBus> {
    inner: B,
    audit: AuditHandle,
}

impl<B: CanBus> AuditBus<B> {
    /// Wraps `inner`, auditing against `cfg`; the handle reads the findings.
    pub fn new(inner: B, cfg: &SafetyConfig) -> (Self, AuditHandle) {
        let audit = AuditHandle(Arc::new(Mutex::new(CommandAudit::new(cfg))));
        (
            Self {
                inner,
                audit: audit.clone(),
            },
            audit,
        )
    }
}

impl<B: CanBus> CanBus for AuditBus<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.audit.lock().on_sent(frame);
        self.inner.send(frame)
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let f = self.inner.recv_timeout(timeout)?;
        if let Some(f) = &f {
            self.audit.lock().on_received(f);
        }
        Ok(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::GripperCtrl;

    fn target(audit: &mut CommandAudit, j: [i32; 6], g: i32) {
        for c in Command::joint_ctrl(j) {
            audit.on_sent(&c.encode());
        }
        audit.on_sent(
            &Command::GripperCtrl(GripperCtrl {
                grippers_angle: g,
                grippers_effort: 1000,
                status_code: 1,
                set_zero: 0,
            })
            .encode(),
        );
    }

    fn measured(audit: &mut CommandAudit, j: [i32; 6]) {
        let fb = [
            Feedback::Joint12 {
                joint_1: j[0],
                joint_2: j[1],
            },
            Feedback::Joint34 {
                joint_3: j[2],
                joint_4: j[3],
            },
            Feedback::Joint56 {
                joint_5: j[4],
                joint_6: j[5],
            },
        ];
        for f in fb {
            audit.on_received(&f.encode());
        }
    }

    #[test]
    fn flags_out_of_limit_targets_and_jumps_but_not_restarts_at_the_measured_pose() {
        let mut a = CommandAudit::new(&SafetyConfig::default());
        measured(&mut a, [0; 6]);
        a.on_received(
            &Feedback::Gripper(crate::feedback::GripperFeedback {
                grippers_angle: 0,
                grippers_effort: 0,
                status_code: 0,
            })
            .encode(),
        );
        target(&mut a, [500, 500, -500, 0, 0, 0], 2000);
        target(&mut a, [1000, 1000, -1000, 0, 0, 0], 4000);
        assert_eq!(a.report().violation_count, 0, "{:?}", a.report().violations);
        // The arm lagged: a hold restarts at the measured pose (a jump back).
        measured(&mut a, [100, 100, -100, 0, 0, 0]);
        target(&mut a, [100, 100, -100, 0, 0, 0], 0);
        assert_eq!(a.report().violation_count, 0, "{:?}", a.report().violations);
        // A jump from both references.
        target(&mut a, [5000, 100, -100, 0, 0, 0], 0);
        assert_eq!(a.report().violation_count, 1);
        // J3 above its 0° limit.
        target(&mut a, [5000, 100, 200, 0, 0, 0], 0);
        assert!(
            a.report().violations[1].contains("axis 2"),
            "{:?}",
            a.report().violations
        );
        assert_eq!(a.report().commands, 5);
        assert_eq!(a.report().targets[1], [1000, 1000, -1000, 0, 0, 0, 4000]);
    }
}
