//! Host → arm frames of piper_sdk's V2 protocol: typed values in SDK integer
//! units, `encode` to a frame, `decode` back, and `validate` with the same
//! range checks piper_sdk applies before it sends anything.

use serde_json::{json, Map, Value};

use super::error::{one_of, DecodeError, RangeError};
use super::frame::CanFrame;
use super::ids;
use super::wire::{be_i32, be_u16, hex_id, payload, put_i32};

/// 0x150 MotionCtrl_1: emergency stop / resume, trajectory and drag-teach control.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MotionCtrl1 {
    /// 0 none, 1 emergency stop, 2 resume (the arm loses power: it falls).
    pub emergency_stop: u8,
    /// Trajectory control, 0..=8: 0 none, 1 pause, 2 continue, 3 clear the
    /// current trajectory, 4 clear all, 5 get the current planned trajectory,
    /// 6 terminate, 7 trajectory transfer, 8 transfer end.
    pub track_ctrl: u8,
    /// Drag-teach control (the SDK's spelling), 0..=7: 0 none, 1 start
    /// recording, 2 stop recording, 3 replay, 4 pause, 5 continue, 6 stop
    /// replay, 7 move to the recording's start.
    pub grag_teach_ctrl: u8,
}

/// 0x151 MotionCtrl_2: control mode, move mode, speed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MotionCtrl2 {
    /// 0 standby, 1 CAN command, 3 Ethernet, 4 Wi-Fi, 7 offline trajectory.
    pub ctrl_mode: u8,
    /// 0 MOVE P, 1 MOVE J, 2 MOVE L, 3 MOVE C, 4 MOVE M, 5 MOVE CPV.
    pub move_mode: u8,
    /// Percent, 0..=100.
    pub move_spd_rate_ctrl: u8,
    /// 0x00 position-velocity, 0xAD MIT, 0xFF invalid.
    pub mit_mode: u8,
    /// Dwell time at each offline-trajectory point, s (0..=254; 255 ends the trajectory).
    pub residence_time: u8,
    /// 0 invalid, 1 upright, 2 side left, 3 side right.
    pub installation_pos: u8,
}

impl MotionCtrl2 {
    /// `MotionCtrl_2(0x01, 0x01, speed, 0x00)`: CAN command mode, MOVE J — what
    /// the SDK demos send before every joint command.
    pub fn can_joint(speed_percent: u8) -> Self {
        Self {
            ctrl_mode: 0x01,
            move_mode: 0x01,
            move_spd_rate_ctrl: speed_percent,
            mit_mode: 0x00,
            residence_time: 0,
            installation_pos: 0,
        }
    }
}

/// 0x159 gripper command.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GripperCtrl {
    /// Stroke, 0.001 mm.
    pub grippers_angle: i32,
    /// 0.001 N·m, 0..=5000.
    pub grippers_effort: u16,
    /// 0x00 disable, 0x01 enable, 0x02 disable + clear error, 0x03 enable + clear error.
    pub status_code: u8,
    /// 0x00, or 0xAE: the current position becomes zero.
    pub set_zero: u8,
}

/// One MIT range: `int((x - min) * (2^bits - 1) / (max - min))` as in the SDK.
#[derive(Clone, Copy, Debug)]
pub struct MitRange {
    /// Lowest accepted value (SI unit of the field).
    pub min: f64,
    /// Highest accepted value.
    pub max: f64,
    /// Width of the packed integer.
    pub bits: u32,
}

impl MitRange {
    fn top(&self) -> f64 {
        f64::from((1u32 << self.bits) - 1)
    }

    /// piper_sdk `FloatToUint`, refusing values outside [min, max] (the SDK
    /// refuses some and silently wraps others; we refuse all).
    pub fn to_uint(&self, field: &'static str, x: f64) -> Result<u16, RangeError> {
        if !(x.is_finite() && self.min <= x && x <= self.max) {
            return Err(RangeError::new(field, x, mit_allowed(field)));
        }
        // Same operation order as the SDK so the truncation lands identically.
        Ok(((x - self.min) * self.top() / (self.max - self.min)) as u16)
    }

    /// piper_sdk `UintToFloat`: the packed integer back to its SI value.
    pub fn to_float(&self, u: u16) -> f64 {
        f64::from(u) * (self.max - self.min) / self.top() + self.min
    }
}

fn mit_allowed(field: &str) -> &'static str {
    match field {
        "pos_ref" => "-12.5..=12.5 rad",
        "vel_ref" => "-45..=45 rad/s",
        "kp" => "0..=500",
        "kd" => "-5..=5",
        _ => "-8..=8 N·m",
    }
}

/// The SDK's fixed MIT ranges (`__JointMitCtrl` defaults; t_ref is ±8, not the
/// docstring's ±18).
///
/// Position reference: ±12.5 rad in 16 bits.
pub const MIT_POS: MitRange = MitRange {
    min: -12.5,
    max: 12.5,
    bits: 16,
};
/// Velocity reference: ±45 rad/s in 12 bits.
pub const MIT_VEL: MitRange = MitRange {
    min: -45.0,
    max: 45.0,
    bits: 12,
};
/// Position gain: 0..=500 in 12 bits.
pub const MIT_KP: MitRange = MitRange {
    min: 0.0,
    max: 500.0,
    bits: 12,
};
/// Velocity gain: ±5 in 12 bits.
pub const MIT_KD: MitRange = MitRange {
    min: -5.0,
    max: 5.0,
    bits: 12,
};
/// Torque reference: ±8 N·m in 8 bits.
pub const MIT_T: MitRange = MitRange {
    min: -8.0,
    max: 8.0,
    bits: 8,
};

/// 0x15A..=0x15F MIT control of one joint; fields are the packed integers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct JointMitCtrl {
    /// 1..=6 (frame id 0x159 + motor_num).
    pub motor_num: u8,
    /// 16 bits, [`MIT_POS`].
    pub pos_ref: u16,
    /// 12 bits, [`MIT_VEL`].
    pub vel_ref: u16,
    /// 12 bits, [`MIT_KP`].
    pub kp: u16,
    /// 12 bits, [`MIT_KD`].
    pub kd: u16,
    /// 8 bits, [`MIT_T`].
    pub t_ref: u8,
}

impl JointMitCtrl {
    /// `JointMitCtrl(motor_num, pos_ref, vel_ref, kp, kd, t_ref)` in SI floats.
    pub fn from_floats(
        motor_num: u8,
        pos_ref: f64,
        vel_ref: f64,
        kp: f64,
        kd: f64,
        t_ref: f64,
    ) -> Result<Self, RangeError> {
        let cmd = Self {
            motor_num,
            pos_ref: MIT_POS.to_uint("pos_ref", pos_ref)?,
            vel_ref: MIT_VEL.to_uint("vel_ref", vel_ref)?,
            kp: MIT_KP.to_uint("kp", kp)?,
            kd: MIT_KD.to_uint("kd", kd)?,
            // 8-bit range: to_uint already bounded it to 0..=255.
            t_ref: MIT_T.to_uint("t_ref", t_ref)? as u8,
        };
        cmd.validate()?;
        Ok(cmd)
    }

    fn validate(&self) -> Result<(), RangeError> {
        if !(1..=6).contains(&self.motor_num) {
            return Err(RangeError::new("motor_num", self.motor_num, "1..=6"));
        }
        for (field, v) in [("vel_ref", self.vel_ref), ("kp", self.kp), ("kd", self.kd)] {
            if v > 0x0FFF {
                return Err(RangeError::new(field, v, "12-bit value 0..=4095"));
            }
        }
        Ok(())
    }

    fn pack(&self) -> [u8; 8] {
        let (v, kp, kd, t) = (self.vel_ref, self.kp, self.kd, self.t_ref);
        let [p_hi, p_lo] = self.pos_ref.to_be_bytes();
        let mut d = [
            p_hi,
            p_lo,
            (v >> 4) as u8,
            (((v & 0xF) << 4) as u8) | ((kp >> 8) & 0xF) as u8,
            (kp & 0xFF) as u8,
            (kd >> 4) as u8,
            (((kd & 0xF) << 4) as u8) | ((t >> 4) & 0xF),
            0,
        ];
        d[7] = ((t << 4) & 0xF0) | mit_crc(&d);
        d
    }

    fn unpack(id: u16, d: &[u8; 8]) -> Result<Self, DecodeError> {
        let want = mit_crc(d);
        let got = d[7] & 0x0F;
        if got != want {
            return Err(DecodeError::BadCrc { id, got, want });
        }
        Ok(Self {
            motor_num: (id - ids::JOINT_MIT_CTRL_1 + 1) as u8,
            pos_ref: u16::from_be_bytes([d[0], d[1]]),
            vel_ref: (u16::from(d[2]) << 4) | u16::from(d[3] >> 4),
            kp: (u16::from(d[3] & 0x0F) << 8) | u16::from(d[4]),
            kd: (u16::from(d[5]) << 4) | u16::from(d[6] >> 4),
            t_ref: ((d[6] & 0x0F) << 4) | (d[7] >> 4),
        })
    }
}

/// crc = (B0 ^ … ^ B6) & 0x0F.
fn mit_crc(d: &[u8; 8]) -> u8 {
    d[..7].iter().fold(0, |acc, b| acc ^ b) & 0x0F
}

/// 0x470 leader/follower (linkage) configuration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MasterSlaveConfig {
    /// 0xFA teaching (leader) arm, 0xFC motion (follower) arm.
    pub linkage_config: u8,
    /// 0x00, 0x10 (feedback → 0x2Bx), 0x20 (→ 0x2Cx).
    pub feedback_offset: u8,
    /// 0x00, 0x10 (control → 0x16x), 0x20 (→ 0x17x).
    pub ctrl_offset: u8,
    /// 0x00, 0x10 or 0x20: offset of the linkage control target ids.
    pub linkage_offset: u8,
}

/// `enable_flag` of [`Command::MotorEnable`] that enables the motors.
pub const ENABLE_FLAG: u8 = 0x02;
/// `enable_flag` of [`Command::MotorEnable`] that disables (releases) them.
pub const DISABLE_FLAG: u8 = 0x01;
/// `motor_num` that addresses all six joint motors.
pub const ALL_MOTORS: u8 = 7;

/// Every host → arm frame piper_sdk's V2 protocol defines, one variant per
/// CAN id.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    /// 0x150, see [`MotionCtrl1`].
    MotionCtrl1(MotionCtrl1),
    /// 0x151, see [`MotionCtrl2`].
    MotionCtrl2(MotionCtrl2),
    /// 0x152, 0.001 mm.
    EndPoseXY {
        /// End-effector X, 0.001 mm.
        x_axis: i32,
        /// End-effector Y, 0.001 mm.
        y_axis: i32,
    },
    /// 0x153, 0.001 mm / 0.001 °.
    EndPoseZRX {
        /// End-effector Z, 0.001 mm.
        z_axis: i32,
        /// Rotation about X, 0.001°.
        rx_axis: i32,
    },
    /// 0x154, 0.001 °.
    EndPoseRYRZ {
        /// Rotation about Y, 0.001°.
        ry_axis: i32,
        /// Rotation about Z, 0.001°.
        rz_axis: i32,
    },
    /// 0x155, 0.001 °.
    JointCtrl12 {
        /// Joint 1 target, 0.001°.
        joint_1: i32,
        /// Joint 2 target, 0.001°.
        joint_2: i32,
    },
    /// 0x156, 0.001 °.
    JointCtrl34 {
        /// Joint 3 target, 0.001°.
        joint_3: i32,
        /// Joint 4 target, 0.001°.
        joint_4: i32,
    },
    /// 0x157, 0.001 °.
    JointCtrl56 {
        /// Joint 5 target, 0.001°.
        joint_5: i32,
        /// Joint 6 target, 0.001°.
        joint_6: i32,
    },
    /// 0x158 MOVE C point index: 0 invalid, 1 start, 2 middle, 3 end.
    MoveCPoint {
        /// 0..=3, as above.
        instruction_num: u8,
    },
    /// 0x159, see [`GripperCtrl`].
    GripperCtrl(GripperCtrl),
    /// 0x15A..=0x15F, see [`JointMitCtrl`].
    JointMit(JointMitCtrl),
    /// 0x470, see [`MasterSlaveConfig`].
    MasterSlaveConfig(MasterSlaveConfig),
    /// 0x471 `EnableArm`/`DisableArm`: flag 0x02 enable, 0x01 disable.
    MotorEnable {
        /// 1..=6 one joint motor, 7 ([`ALL_MOTORS`]) all six; the SDK also accepts 0xFF.
        motor_num: u8,
        /// [`ENABLE_FLAG`] or [`DISABLE_FLAG`].
        enable_flag: u8,
    },
    /// 0x472: content 1 = angle limits/max speed (answer 0x473), 2 = max acc (0x47C).
    SearchMotorLimits {
        /// The joint motor to query, 1..=6 (the SDK's check also lets 7 through).
        motor_num: u8,
        /// 1 or 2, as above.
        search_content: u8,
    },
    /// 0x4AF `01 00 …`.
    FirmwareRequest,
}

impl Command {
    /// The three frames of `JointCtrl(j1..j6)` (0.001 °).
    pub fn joint_ctrl(j: [i32; 6]) -> [Command; 3] {
        [
            Command::JointCtrl12 {
                joint_1: j[0],
                joint_2: j[1],
            },
            Command::JointCtrl34 {
                joint_3: j[2],
                joint_4: j[3],
            },
            Command::JointCtrl56 {
                joint_5: j[4],
                joint_6: j[5],
            },
        ]
    }

    /// The three frames of `EndPoseCtrl(X, Y, Z, RX, RY, RZ)`.
    pub fn end_pose_ctrl(p: [i32; 6]) -> [Command; 3] {
        [
            Command::EndPoseXY {
                x_axis: p[0],
                y_axis: p[1],
            },
            Command::EndPoseZRX {
                z_axis: p[2],
                rx_axis: p[3],
            },
            Command::EndPoseRYRZ {
                ry_axis: p[4],
                rz_axis: p[5],
            },
        ]
    }

    /// `EnableArm(motor_num)`: 0x471 with [`ENABLE_FLAG`].
    pub fn enable(motor_num: u8) -> Command {
        Command::MotorEnable {
            motor_num,
            enable_flag: ENABLE_FLAG,
        }
    }

    /// `DisableArm(motor_num)`: 0x471 with [`DISABLE_FLAG`].
    pub fn disable(motor_num: u8) -> Command {
        Command::MotorEnable {
            motor_num,
            enable_flag: DISABLE_FLAG,
        }
    }

    /// The CAN id this command is sent on.
    pub fn id(&self) -> u16 {
        match self {
            Command::MotionCtrl1(_) => ids::MOTION_CTRL_1,
            Command::MotionCtrl2(_) => ids::MOTION_CTRL_2,
            Command::EndPoseXY { .. } => ids::END_POSE_XY,
            Command::EndPoseZRX { .. } => ids::END_POSE_Z_RX,
            Command::EndPoseRYRZ { .. } => ids::END_POSE_RY_RZ,
            Command::JointCtrl12 { .. } => ids::JOINT_CTRL_12,
            Command::JointCtrl34 { .. } => ids::JOINT_CTRL_34,
            Command::JointCtrl56 { .. } => ids::JOINT_CTRL_56,
            Command::MoveCPoint { .. } => ids::MOVE_C_POINT,
            Command::GripperCtrl(_) => ids::GRIPPER_CTRL,
            // Out-of-range motors are caught by `validate`; clamp so `id` stays total.
            Command::JointMit(m) => ids::JOINT_MIT_CTRL_1 + u16::from(m.motor_num.clamp(1, 6) - 1),
            Command::MasterSlaveConfig(_) => ids::MASTER_SLAVE_CONFIG,
            Command::MotorEnable { .. } => ids::MOTOR_ENABLE,
            Command::SearchMotorLimits { .. } => ids::SEARCH_MOTOR_LIMITS,
            Command::FirmwareRequest => ids::FIRMWARE,
        }
    }

    /// The SDK's refusals (`ValueError`s in `piper_msgs/msg_v2/transmit`).
    pub fn validate(&self) -> Result<(), RangeError> {
        match *self {
            Command::MotionCtrl1(m) => {
                one_of(
                    "emergency_stop",
                    m.emergency_stop,
                    &[0, 1, 2],
                    "0x00, 0x01, 0x02",
                )?;
                if m.track_ctrl > 8 {
                    return Err(RangeError::new("track_ctrl", m.track_ctrl, "0..=8"));
                }
                if m.grag_teach_ctrl > 7 {
                    return Err(RangeError::new(
                        "grag_teach_ctrl",
                        m.grag_teach_ctrl,
                        "0..=7",
                    ));
                }
                Ok(())
            }
            Command::MotionCtrl2(m) => {
                one_of(
                    "ctrl_mode",
                    m.ctrl_mode,
                    &[0, 1, 3, 4, 7],
                    "0x00, 0x01, 0x03, 0x04, 0x07",
                )?;
                if m.move_mode > 5 {
                    return Err(RangeError::new("move_mode", m.move_mode, "0..=5"));
                }
                if m.move_spd_rate_ctrl > 100 {
                    return Err(RangeError::new(
                        "move_spd_rate_ctrl",
                        m.move_spd_rate_ctrl,
                        "0..=100",
                    ));
                }
                one_of(
                    "mit_mode",
                    m.mit_mode,
                    &[0x00, 0xAD, 0xFF],
                    "0x00, 0xAD, 0xFF",
                )?;
                if m.installation_pos > 3 {
                    return Err(RangeError::new(
                        "installation_pos",
                        m.installation_pos,
                        "0..=3",
                    ));
                }
                Ok(())
            }
            Command::EndPoseXY { .. }
            | Command::EndPoseZRX { .. }
            | Command::EndPoseRYRZ { .. }
            | Command::JointCtrl12 { .. }
            | Command::JointCtrl34 { .. }
            | Command::JointCtrl56 { .. }
            | Command::FirmwareRequest => Ok(()),
            Command::MoveCPoint { instruction_num } => one_of(
                "instruction_num",
                instruction_num,
                &[0, 1, 2, 3],
                "0x00..=0x03",
            ),
            Command::GripperCtrl(g) => {
                if g.grippers_effort > 5000 {
                    return Err(RangeError::new(
                        "grippers_effort",
                        g.grippers_effort,
                        "0..=5000",
                    ));
                }
                one_of("status_code", g.status_code, &[0, 1, 2, 3], "0x00..=0x03")?;
                one_of("set_zero", g.set_zero, &[0x00, 0xAE], "0x00, 0xAE")
            }
            Command::JointMit(m) => m.validate(),
            Command::MasterSlaveConfig(c) => {
                one_of(
                    "linkage_config",
                    c.linkage_config,
                    &[0x00, 0xFA, 0xFC],
                    "0x00, 0xFA, 0xFC",
                )?;
                for (f, v) in [
                    ("feedback_offset", c.feedback_offset),
                    ("ctrl_offset", c.ctrl_offset),
                    ("linkage_offset", c.linkage_offset),
                ] {
                    one_of(f, v, &[0x00, 0x10, 0x20], "0x00, 0x10, 0x20")?;
                }
                Ok(())
            }
            Command::MotorEnable {
                motor_num,
                enable_flag,
            } => {
                one_of(
                    "motor_num",
                    motor_num,
                    &[1, 2, 3, 4, 5, 6, 7, 0xFF],
                    "1..=7, 0xFF",
                )?;
                one_of(
                    "enable_flag",
                    enable_flag,
                    &[DISABLE_FLAG, ENABLE_FLAG],
                    "0x01, 0x02",
                )
            }
            Command::SearchMotorLimits {
                motor_num,
                search_content,
            } => {
                one_of("motor_num", motor_num, &[1, 2, 3, 4, 5, 6, 7], "1..=7")?;
                one_of("search_content", search_content, &[1, 2], "0x01, 0x02")
            }
        }
    }

    /// The frame, byte for byte as piper_sdk's `EncodeMessage` builds it.
    /// Encoding is total; call [`Command::validate`] for the SDK's range checks.
    pub fn encode(&self) -> CanFrame {
        let mut d = [0u8; 8];
        match *self {
            Command::MotionCtrl1(m) => {
                d[..3].copy_from_slice(&[m.emergency_stop, m.track_ctrl, m.grag_teach_ctrl]);
            }
            Command::MotionCtrl2(m) => {
                d[..6].copy_from_slice(&[
                    m.ctrl_mode,
                    m.move_mode,
                    m.move_spd_rate_ctrl,
                    m.mit_mode,
                    m.residence_time,
                    m.installation_pos,
                ]);
            }
            Command::EndPoseXY {
                x_axis: a,
                y_axis: b,
            }
            | Command::EndPoseZRX {
                z_axis: a,
                rx_axis: b,
            }
            | Command::EndPoseRYRZ {
                ry_axis: a,
                rz_axis: b,
            }
            | Command::JointCtrl12 {
                joint_1: a,
                joint_2: b,
            }
            | Command::JointCtrl34 {
                joint_3: a,
                joint_4: b,
            }
            | Command::JointCtrl56 {
                joint_5: a,
                joint_6: b,
            } => {
                put_i32(&mut d, 0, a);
                put_i32(&mut d, 4, b);
            }
            Command::MoveCPoint { instruction_num } => d[0] = instruction_num,
            Command::GripperCtrl(g) => {
                put_i32(&mut d, 0, g.grippers_angle);
                d[4..6].copy_from_slice(&g.grippers_effort.to_be_bytes());
                d[6] = g.status_code;
                d[7] = g.set_zero;
            }
            Command::JointMit(m) => d = m.pack(),
            Command::MasterSlaveConfig(c) => {
                d[..4].copy_from_slice(&[
                    c.linkage_config,
                    c.feedback_offset,
                    c.ctrl_offset,
                    c.linkage_offset,
                ]);
            }
            Command::MotorEnable {
                motor_num,
                enable_flag,
            } => {
                d[0] = motor_num;
                d[1] = enable_flag;
            }
            Command::SearchMotorLimits {
                motor_num,
                search_content,
            } => {
                d[0] = motor_num;
                d[1] = search_content;
            }
            Command::FirmwareRequest => d[0] = 0x01,
        }
        CanFrame::full(self.id(), d)
    }

    /// Decodes a command frame (ours, or a leader arm's in linkage mode).
    pub fn decode(frame: &CanFrame) -> Result<Command, DecodeError> {
        let id = frame.id();
        let cmd = match id {
            ids::MOTION_CTRL_1 => {
                let d = payload(frame, 3)?;
                Command::MotionCtrl1(MotionCtrl1 {
                    emergency_stop: d[0],
                    track_ctrl: d[1],
                    grag_teach_ctrl: d[2],
                })
            }
            ids::MOTION_CTRL_2 => {
                let d = payload(frame, 6)?;
                Command::MotionCtrl2(MotionCtrl2 {
                    ctrl_mode: d[0],
                    move_mode: d[1],
                    move_spd_rate_ctrl: d[2],
                    mit_mode: d[3],
                    residence_time: d[4],
                    installation_pos: d[5],
                })
            }
            ids::END_POSE_XY..=ids::JOINT_CTRL_56 => {
                let d = payload(frame, 8)?;
                let (a, b) = (be_i32(&d, 0), be_i32(&d, 4));
                match id {
                    ids::END_POSE_XY => Command::EndPoseXY {
                        x_axis: a,
                        y_axis: b,
                    },
                    ids::END_POSE_Z_RX => Command::EndPoseZRX {
                        z_axis: a,
                        rx_axis: b,
                    },
                    ids::END_POSE_RY_RZ => Command::EndPoseRYRZ {
                        ry_axis: a,
                        rz_axis: b,
                    },
                    ids::JOINT_CTRL_12 => Command::JointCtrl12 {
                        joint_1: a,
                        joint_2: b,
                    },
                    ids::JOINT_CTRL_34 => Command::JointCtrl34 {
                        joint_3: a,
                        joint_4: b,
                    },
                    _ => Command::JointCtrl56 {
                        joint_5: a,
                        joint_6: b,
                    },
                }
            }
            ids::MOVE_C_POINT => Command::MoveCPoint {
                instruction_num: payload(frame, 1)?[0],
            },
            ids::GRIPPER_CTRL => {
                let d = payload(frame, 8)?;
                Command::GripperCtrl(GripperCtrl {
                    grippers_angle: be_i32(&d, 0),
                    grippers_effort: be_u16(&d, 4),
                    status_code: d[6],
                    set_zero: d[7],
                })
            }
            ids::JOINT_MIT_CTRL_1..=ids::JOINT_MIT_CTRL_6 => {
                Command::JointMit(JointMitCtrl::unpack(id, &payload(frame, 8)?)?)
            }
            ids::MASTER_SLAVE_CONFIG => {
                let d = payload(frame, 4)?;
                Command::MasterSlaveConfig(MasterSlaveConfig {
                    linkage_config: d[0],
                    feedback_offset: d[1],
                    ctrl_offset: d[2],
                    linkage_offset: d[3],
                })
            }
            ids::MOTOR_ENABLE => {
                let d = payload(frame, 2)?;
                Command::MotorEnable {
                    motor_num: d[0],
                    enable_flag: d[1],
                }
            }
            ids::SEARCH_MOTOR_LIMITS => {
                let d = payload(frame, 2)?;
                Command::SearchMotorLimits {
                    motor_num: d[0],
                    search_content: d[1],
                }
            }
            ids::FIRMWARE => {
                payload(frame, 1)?;
                Command::FirmwareRequest
            }
            _ => return Err(DecodeError::UnknownId(id)),
        };
        Ok(cmd)
    }

    /// snake_case name used as `kind` in JSON.
    pub fn kind(&self) -> &'static str {
        match self {
            Command::MotionCtrl1(_) => "motion_ctrl_1",
            Command::MotionCtrl2(_) => "motion_ctrl_2",
            Command::EndPoseXY { .. } => "end_pose_ctrl_xy",
            Command::EndPoseZRX { .. } => "end_pose_ctrl_z_rx",
            Command::EndPoseRYRZ { .. } => "end_pose_ctrl_ry_rz",
            Command::JointCtrl12 { .. } => "joint_ctrl_12",
            Command::JointCtrl34 { .. } => "joint_ctrl_34",
            Command::JointCtrl56 { .. } => "joint_ctrl_56",
            Command::MoveCPoint { .. } => "move_c_point",
            Command::GripperCtrl(_) => "gripper_ctrl",
            Command::JointMit(_) => "joint_mit_ctrl",
            Command::MasterSlaveConfig(_) => "master_slave_config",
            Command::MotorEnable { .. } => "motor_enable",
            Command::SearchMotorLimits { .. } => "search_motor_limits",
            Command::FirmwareRequest => "firmware_request",
        }
    }

    /// `{id, kind, …fields}` with piper_sdk field names and integer units.
    pub fn to_json(&self) -> Value {
        let mut m = Map::new();
        m.insert("id".into(), hex_id(self.id()).into());
        m.insert("kind".into(), self.kind().into());
        m.insert("direction".into(), "command".into());
        let fields = match *self {
            Command::MotionCtrl1(c) => json!({
                "emergency_stop": c.emergency_stop, "track_ctrl": c.track_ctrl,
                "grag_teach_ctrl": c.grag_teach_ctrl,
            }),
            Command::MotionCtrl2(c) => json!({
                "ctrl_mode": c.ctrl_mode, "move_mode": c.move_mode,
                "move_spd_rate_ctrl": c.move_spd_rate_ctrl, "mit_mode": c.mit_mode,
                "residence_time": c.residence_time, "installation_pos": c.installation_pos,
            }),
            Command::EndPoseXY { x_axis, y_axis } => json!({"X_axis": x_axis, "Y_axis": y_axis}),
            Command::EndPoseZRX { z_axis, rx_axis } => {
                json!({"Z_axis": z_axis, "RX_axis": rx_axis})
            }
            Command::EndPoseRYRZ { ry_axis, rz_axis } => {
                json!({"RY_axis": ry_axis, "RZ_axis": rz_axis})
            }
            Command::JointCtrl12 { joint_1, joint_2 } => {
                json!({"joint_1": joint_1, "joint_2": joint_2})
            }
            Command::JointCtrl34 { joint_3, joint_4 } => {
                json!({"joint_3": joint_3, "joint_4": joint_4})
            }
            Command::JointCtrl56 { joint_5, joint_6 } => {
                json!({"joint_5": joint_5, "joint_6": joint_6})
            }
            Command::MoveCPoint { instruction_num } => json!({"instruction_num": instruction_num}),
            Command::GripperCtrl(g) => json!({
                "grippers_angle": g.grippers_angle, "grippers_effort": g.grippers_effort,
                "status_code": g.status_code, "set_zero": g.set_zero,
            }),
            Command::JointMit(c) => json!({
                "motor_num": c.motor_num, "pos_ref": c.pos_ref, "vel_ref": c.vel_ref,
                "kp": c.kp, "kd": c.kd, "t_ref": c.t_ref,
                "pos_ref_rad": MIT_POS.to_float(c.pos_ref), "vel_ref_rad_s": MIT_VEL.to_float(c.vel_ref),
                "kp_value": MIT_KP.to_float(c.kp), "kd_value": MIT_KD.to_float(c.kd),
                "t_ref_nm": MIT_T.to_float(u16::from(c.t_ref)),
            }),
            Command::MasterSlaveConfig(c) => json!({
                "linkage_config": c.linkage_config, "feedback_offset": c.feedback_offset,
                "ctrl_offset": c.ctrl_offset, "linkage_offset": c.linkage_offset,
            }),
            Command::MotorEnable {
                motor_num,
                enable_flag,
            } => json!({
                "motor_num": motor_num, "enable_flag": enable_flag,
                "action": match enable_flag { ENABLE_FLAG => "enable", DISABLE_FLAG => "disable", _ => "unknown" },
            }),
            Command::SearchMotorLimits {
                motor_num,
                search_content,
            } => json!({
                "motor_num": motor_num, "search_content": search_content,
            }),
            Command::FirmwareRequest => json!({}),
        };
        if let Value::Object(f) = fields {
            m.extend(f);
        }
        Value::Object(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frame(s: &str) -> CanFrame {
        s.parse().expect("test frame")
    }

    #[test]
    fn mit_vectors_of_the_research_file() {
        // The frames piper_sdk 0.6.2 sent for these calls (also in
        // sdk_vectors.json).
        let a = JointMitCtrl::from_floats(1, 0.5, 0.0, 10.0, 0.8, 0.0).unwrap();
        assert_eq!(Command::JointMit(a).encode(), frame("15A#851E7FF0519477F6"));
        let b = JointMitCtrl::from_floats(6, -1.0, 2.0, 50.0, 1.0, 3.0).unwrap();
        assert_eq!(Command::JointMit(b).encode(), frame("15F#75C285A199999AF9"));
    }

    #[test]
    fn mit_crc_mismatch_is_an_error() {
        let err = Command::decode(&frame("15A#851E7FF0519477F5")).unwrap_err();
        assert!(
            matches!(err, DecodeError::BadCrc { id: 0x15A, .. }),
            "{err}"
        );
    }

    #[test]
    fn short_and_unknown_frames_are_errors() {
        assert_eq!(
            Command::decode(&frame("155#0000")),
            Err(DecodeError::Short {
                id: 0x155,
                len: 2,
                need: 8
            })
        );
        assert_eq!(
            Command::decode(&frame("123#00")),
            Err(DecodeError::UnknownId(0x123))
        );
        assert!(Command::decode(&frame("4AF#")).is_err());
    }

    #[test]
    fn mit_refuses_out_of_range_floats() {
        assert!(JointMitCtrl::from_floats(1, f64::NAN, 0.0, 0.0, 0.0, 0.0).is_err());
        assert!(JointMitCtrl::from_floats(1, 0.0, 45.1, 0.0, 0.0, 0.0).is_err());
        assert!(JointMitCtrl::from_floats(7, 0.0, 0.0, 0.0, 0.0, 0.0).is_err());
        assert!(JointMitCtrl::from_floats(0, 0.0, 0.0, 0.0, 0.0, 0.0).is_err());
    }

    fn any_command() -> impl Strategy<Value = Command> {
        let i = any::<i32>;
        prop_oneof![
            (0u8..3, 0u8..9, 0u8..8).prop_map(|(e, t, g)| Command::MotionCtrl1(MotionCtrl1 {
                emergency_stop: e,
                track_ctrl: t,
                grag_teach_ctrl: g
            })),
            (any::<[u8; 6]>()).prop_map(|b| Command::MotionCtrl2(MotionCtrl2 {
                ctrl_mode: b[0],
                move_mode: b[1],
                move_spd_rate_ctrl: b[2],
                mit_mode: b[3],
                residence_time: b[4],
                installation_pos: b[5]
            })),
            (i(), i()).prop_map(|(a, b)| Command::EndPoseXY {
                x_axis: a,
                y_axis: b
            }),
            (i(), i()).prop_map(|(a, b)| Command::EndPoseZRX {
                z_axis: a,
                rx_axis: b
            }),
            (i(), i()).prop_map(|(a, b)| Command::EndPoseRYRZ {
                ry_axis: a,
                rz_axis: b
            }),
            (i(), i()).prop_map(|(a, b)| Command::JointCtrl12 {
                joint_1: a,
                joint_2: b
            }),
            (i(), i()).prop_map(|(a, b)| Command::JointCtrl34 {
                joint_3: a,
                joint_4: b
            }),
            (i(), i()).prop_map(|(a, b)| Command::JointCtrl56 {
                joint_5: a,
                joint_6: b
            }),
            any::<u8>().prop_map(|n| Command::MoveCPoint { instruction_num: n }),
            (i(), any::<u16>(), any::<u8>(), any::<u8>()).prop_map(|(a, e, c, z)| {
                Command::GripperCtrl(GripperCtrl {
                    grippers_angle: a,
                    grippers_effort: e,
                    status_code: c,
                    set_zero: z,
                })
            }),
            (
                1u8..=6,
                any::<u16>(),
                0u16..4096,
                0u16..4096,
                0u16..4096,
                any::<u8>()
            )
                .prop_map(|(m, p, v, kp, kd, t)| Command::JointMit(JointMitCtrl {
                    motor_num: m,
                    pos_ref: p,
                    vel_ref: v,
                    kp,
                    kd,
                    t_ref: t
                })),
            any::<[u8; 4]>().prop_map(|b| Command::MasterSlaveConfig(MasterSlaveConfig {
                linkage_config: b[0],
                feedback_offset: b[1],
                ctrl_offset: b[2],
                linkage_offset: b[3]
            })),
            (any::<u8>(), any::<u8>()).prop_map(|(m, f)| Command::MotorEnable {
                motor_num: m,
                enable_flag: f
            }),
            (any::<u8>(), any::<u8>()).prop_map(|(m, c)| Command::SearchMotorLimits {
                motor_num: m,
                search_content: c
            }),
            Just(Command::FirmwareRequest),
        ]
    }

    proptest! {
        #[test]
        fn encode_decode_round_trip(cmd in any_command()) {
            let f = cmd.encode();
            prop_assert_eq!(f.len(), 8);
            prop_assert_eq!(Command::decode(&f), Ok(cmd));
        }

        #[test]
        fn mit_floats_round_trip_within_one_step(
            p in -12.5f64..=12.5, v in -45f64..=45.0, kp in 0f64..=500.0,
            kd in -5f64..=5.0, t in -8f64..=8.0, m in 1u8..=6,
        ) {
            let c = JointMitCtrl::from_floats(m, p, v, kp, kd, t).unwrap();
            let Ok(Command::JointMit(back)) = Command::decode(&Command::JointMit(c).encode()) else {
                return Err(TestCaseError::fail("MIT frame did not decode"));
            };
            // Truncation loses at most one quantisation step.
            for (x, r, u) in [(p, MIT_POS, back.pos_ref), (v, MIT_VEL, back.vel_ref),
                              (kp, MIT_KP, back.kp), (kd, MIT_KD, back.kd), (t, MIT_T, u16::from(back.t_ref))] {
                let step = (r.max - r.min) / r.top();
                let y = r.to_float(u);
                prop_assert!(y <= x + 1e-9 && x - y <= step + 1e-9, "{} -> {}", x, y);
            }
        }

        #[test]
        fn decode_never_panics(id in 0u16..=0x7FF, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let f = CanFrame::new(id, &data).unwrap();
            let _ = Command::decode(&f);
        }
    }
}
