//! Arm → host frames of piper_sdk's V2 protocol. `decode` mirrors piper_sdk's
//! `DecodeMessage` (signedness included); `encode` exists for the simulator.

use serde_json::{json, Map, Value};

use super::command::Command;
use super::error::DecodeError;
use super::frame::CanFrame;
use super::ids;
use super::wire::{be_i16, be_i32, be_u16, hex_id, payload, put_i32, put_u16};

/// SDK effort coefficients: effort (0.001 N·m) = current (0.001 A) × k.
///
/// Joints 1..=3.
pub const EFFORT_COEFF_J1_3: f64 = 1.18125;
/// Joints 4..=6.
pub const EFFORT_COEFF_J4_6: f64 = 0.95844;

/// 0x2A1 arm status.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ArmStatus {
    /// Control mode, indexes [`CTRL_MODE_NAMES`] (0 standby, 1 CAN command, …).
    pub ctrl_mode: u8,
    /// Arm state, indexes [`ARM_STATUS_NAMES`] (0 normal, 1 emergency stop, …).
    pub arm_status: u8,
    /// Move mode in effect, indexes [`MODE_FEED_NAMES`] (0 MOVE P, 1 MOVE J, …).
    pub mode_feed: u8,
    /// Drag-teach state, indexes [`TEACH_STATUS_NAMES`].
    pub teach_status: u8,
    /// 0 target reached, 1 not reached ([`MOTION_STATUS_NAMES`]).
    pub motion_status: u8,
    /// Current point of an offline trajectory.
    pub trajectory_num: u8,
    /// Big-endian B6..B7: bits 8..=13 joint 1..6 angle limit, bits 0..=5 joint 1..6 communication error.
    pub err_code: u16,
}

/// [`ArmStatus::arm_status`]: no fault.
pub const ARM_STATUS_NORMAL: u8 = 0x00;
/// [`ArmStatus::arm_status`]: emergency stop engaged.
pub const ARM_STATUS_EMERGENCY_STOP: u8 = 0x01;

impl ArmStatus {
    /// Whether `joint` (1..=6) is at its angle limit (`err_code` bit 7 + joint);
    /// false for other `joint`s.
    pub fn joint_angle_limit(&self, joint: u8) -> bool {
        (1..=6).contains(&joint) && self.err_code & (1 << (7 + joint)) != 0
    }

    /// Whether `joint` (1..=6) has a communication error (`err_code` bit
    /// joint − 1); false for other `joint`s.
    pub fn joint_comm_error(&self, joint: u8) -> bool {
        (1..=6).contains(&joint) && self.err_code & (1 << (joint - 1)) != 0
    }

    /// Whether the arm reports [`ARM_STATUS_EMERGENCY_STOP`].
    pub fn is_emergency_stop(&self) -> bool {
        self.arm_status == ARM_STATUS_EMERGENCY_STOP
    }
}

/// 0x2A8 gripper feedback.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GripperFeedback {
    /// Stroke, 0.001 mm.
    pub grippers_angle: i32,
    /// 0.001 N·m.
    pub grippers_effort: i16,
    /// Bits: 0 low voltage, 1 motor over-temp, 2 over-current, 3 driver over-temp,
    /// 4 sensor error, 5 driver error, 6 enabled, 7 zeroed.
    pub status_code: u8,
}

impl GripperFeedback {
    /// Status bit 6: the gripper driver is enabled.
    pub fn enabled(&self) -> bool {
        self.status_code & 0x40 != 0
    }
}

/// 0x251..=0x256 high-speed driver feedback.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HighSpeed {
    /// 1..=6.
    pub motor: u8,
    /// 0.001 rad/s.
    pub motor_speed: i16,
    /// 0.001 A. Documented uint16, decoded signed by the SDK — so do we.
    pub current: i16,
    /// Motor position, 0.001 rad.
    pub pos: i32,
}

impl HighSpeed {
    /// piper_sdk `cal_effort`: 0.001 N·m.
    pub fn effort(&self) -> f64 {
        let k = if self.motor <= 3 {
            EFFORT_COEFF_J1_3
        } else {
            EFFORT_COEFF_J4_6
        };
        f64::from(self.current) * k
    }
}

/// 0x261..=0x266 low-speed driver feedback.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LowSpeed {
    /// 1..=6.
    pub motor: u8,
    /// 0.1 V.
    pub vol: u16,
    /// Driver temperature, °C.
    pub foc_temp: i16,
    /// Motor temperature, °C.
    pub motor_temp: i8,
    /// Bits: 0 low voltage, 1 motor over-temp, 2 over-current, 3 driver over-temp,
    /// 4 collision protection, 5 driver error, 6 enabled, 7 stall protection.
    pub foc_status_code: u8,
    /// 0.001 A.
    pub bus_current: u16,
}

/// [`LowSpeed::foc_status_code`] bit 6: the driver is enabled.
pub const DRIVER_ENABLED_BIT: u8 = 0x40;

impl LowSpeed {
    /// `GetArmEnableStatus()` for this motor.
    pub fn enabled(&self) -> bool {
        self.foc_status_code & DRIVER_ENABLED_BIT != 0
    }
}

/// 0x473: answer to 0x472 content 1.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MotorAngleLimitMaxSpd {
    /// The joint motor answered for, 1..=6.
    pub motor_num: u8,
    /// 0.1 °.
    pub max_angle_limit: i16,
    /// 0.1 °.
    pub min_angle_limit: i16,
    /// 0.001 rad/s.
    pub max_joint_spd: u16,
}

/// Every arm → host frame piper_sdk's V2 protocol defines, one variant per
/// CAN id.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feedback {
    /// 0x2A1, see [`ArmStatus`].
    Status(ArmStatus),
    /// 0x2A2, 0.001 mm.
    EndPoseXY {
        /// End-effector X, 0.001 mm.
        x_axis: i32,
        /// End-effector Y, 0.001 mm.
        y_axis: i32,
    },
    /// 0x2A3, 0.001 mm / 0.001 °.
    EndPoseZRX {
        /// End-effector Z, 0.001 mm.
        z_axis: i32,
        /// Rotation about X, 0.001°.
        rx_axis: i32,
    },
    /// 0x2A4, 0.001 °.
    EndPoseRYRZ {
        /// Rotation about Y, 0.001°.
        ry_axis: i32,
        /// Rotation about Z, 0.001°.
        rz_axis: i32,
    },
    /// 0x2A5, 0.001 °.
    Joint12 {
        /// Joint 1 angle, 0.001°.
        joint_1: i32,
        /// Joint 2 angle, 0.001°.
        joint_2: i32,
    },
    /// 0x2A6, 0.001 °.
    Joint34 {
        /// Joint 3 angle, 0.001°.
        joint_3: i32,
        /// Joint 4 angle, 0.001°.
        joint_4: i32,
    },
    /// 0x2A7, 0.001 °.
    Joint56 {
        /// Joint 5 angle, 0.001°.
        joint_5: i32,
        /// Joint 6 angle, 0.001°.
        joint_6: i32,
    },
    /// 0x2A8, see [`GripperFeedback`].
    Gripper(GripperFeedback),
    /// 0x251..=0x256, see [`HighSpeed`].
    HighSpeed(HighSpeed),
    /// 0x261..=0x266, see [`LowSpeed`].
    LowSpeed(LowSpeed),
    /// 0x473, see [`MotorAngleLimitMaxSpd`].
    MotorAngleLimitMaxSpd(MotorAngleLimitMaxSpd),
    /// 0x47C: answer to 0x472 content 2, 0.001 rad/s².
    MotorMaxAccLimit {
        /// The joint motor answered for, 1..=6.
        joint_motor_num: u8,
        /// Max joint acceleration, 0.001 rad/s².
        max_joint_acc: u16,
    },
    /// 0x476: index = low byte of the answered instruction id (0x71 for 0x471).
    InstructionResponse {
        /// Low byte of the answered instruction's id.
        instruction_index: u8,
        /// 1 when the answered instruction set a motor's current position as
        /// its zero; 0 otherwise (failed or not a zero setting).
        is_set_zero_successfully: u8,
    },
    /// 0x4AF answer: one chunk of the firmware version string.
    Firmware {
        /// The frame's bytes; only the first `len` are meaningful.
        data: [u8; 8],
        /// Data length of the frame, 0..=8.
        len: u8,
    },
    /// 0x151 / 0x155..=0x157 / 0x159 sent by a leader (teaching) arm in linkage mode.
    Linkage(Command),
}

const LINKAGE_IDS: [u16; 5] = [
    ids::MOTION_CTRL_2,
    ids::JOINT_CTRL_12,
    ids::JOINT_CTRL_34,
    ids::JOINT_CTRL_56,
    ids::GRIPPER_CTRL,
];

impl Feedback {
    /// Decodes a frame the arm (or a leader arm) sends.
    pub fn decode(frame: &CanFrame) -> Result<Feedback, DecodeError> {
        let id = frame.id();
        let fb = match id {
            ids::STATUS => {
                let d = payload(frame, 8)?;
                Feedback::Status(ArmStatus {
                    ctrl_mode: d[0],
                    arm_status: d[1],
                    mode_feed: d[2],
                    teach_status: d[3],
                    motion_status: d[4],
                    trajectory_num: d[5],
                    err_code: be_u16(&d, 6),
                })
            }
            ids::FB_END_POSE_XY..=ids::FB_JOINT_56 => {
                let d = payload(frame, 8)?;
                let (a, b) = (be_i32(&d, 0), be_i32(&d, 4));
                match id {
                    ids::FB_END_POSE_XY => Feedback::EndPoseXY {
                        x_axis: a,
                        y_axis: b,
                    },
                    ids::FB_END_POSE_Z_RX => Feedback::EndPoseZRX {
                        z_axis: a,
                        rx_axis: b,
                    },
                    ids::FB_END_POSE_RY_RZ => Feedback::EndPoseRYRZ {
                        ry_axis: a,
                        rz_axis: b,
                    },
                    ids::FB_JOINT_12 => Feedback::Joint12 {
                        joint_1: a,
                        joint_2: b,
                    },
                    ids::FB_JOINT_34 => Feedback::Joint34 {
                        joint_3: a,
                        joint_4: b,
                    },
                    _ => Feedback::Joint56 {
                        joint_5: a,
                        joint_6: b,
                    },
                }
            }
            ids::FB_GRIPPER => {
                let d = payload(frame, 7)?;
                Feedback::Gripper(GripperFeedback {
                    grippers_angle: be_i32(&d, 0),
                    grippers_effort: be_i16(&d, 4),
                    status_code: d[6],
                })
            }
            ids::HIGH_SPEED_1..=ids::HIGH_SPEED_6 => {
                let d = payload(frame, 8)?;
                Feedback::HighSpeed(HighSpeed {
                    motor: (id - ids::HIGH_SPEED_1 + 1) as u8,
                    motor_speed: be_i16(&d, 0),
                    current: be_i16(&d, 2),
                    pos: be_i32(&d, 4),
                })
            }
            ids::LOW_SPEED_1..=ids::LOW_SPEED_6 => {
                let d = payload(frame, 8)?;
                Feedback::LowSpeed(LowSpeed {
                    motor: (id - ids::LOW_SPEED_1 + 1) as u8,
                    vol: be_u16(&d, 0),
                    foc_temp: be_i16(&d, 2),
                    motor_temp: d[4] as i8,
                    foc_status_code: d[5],
                    bus_current: be_u16(&d, 6),
                })
            }
            ids::MOTOR_ANGLE_LIMIT_MAX_SPD => {
                let d = payload(frame, 7)?;
                Feedback::MotorAngleLimitMaxSpd(MotorAngleLimitMaxSpd {
                    motor_num: d[0],
                    max_angle_limit: i16::from_be_bytes([d[1], d[2]]),
                    min_angle_limit: i16::from_be_bytes([d[3], d[4]]),
                    max_joint_spd: u16::from_be_bytes([d[5], d[6]]),
                })
            }
            ids::MOTOR_MAX_ACC_LIMIT => {
                let d = payload(frame, 3)?;
                Feedback::MotorMaxAccLimit {
                    joint_motor_num: d[0],
                    max_joint_acc: u16::from_be_bytes([d[1], d[2]]),
                }
            }
            ids::INSTRUCTION_RESPONSE => {
                let d = payload(frame, 2)?;
                Feedback::InstructionResponse {
                    instruction_index: d[0],
                    is_set_zero_successfully: d[1],
                }
            }
            ids::FIRMWARE => Feedback::Firmware {
                data: payload(frame, 0)?,
                len: frame.len() as u8,
            },
            _ if LINKAGE_IDS.contains(&id) => Feedback::Linkage(Command::decode(frame)?),
            _ => return Err(DecodeError::UnknownId(id)),
        };
        Ok(fb)
    }

    /// The CAN id this feedback arrives on.
    pub fn id(&self) -> u16 {
        match self {
            Feedback::Status(_) => ids::STATUS,
            Feedback::EndPoseXY { .. } => ids::FB_END_POSE_XY,
            Feedback::EndPoseZRX { .. } => ids::FB_END_POSE_Z_RX,
            Feedback::EndPoseRYRZ { .. } => ids::FB_END_POSE_RY_RZ,
            Feedback::Joint12 { .. } => ids::FB_JOINT_12,
            Feedback::Joint34 { .. } => ids::FB_JOINT_34,
            Feedback::Joint56 { .. } => ids::FB_JOINT_56,
            Feedback::Gripper(_) => ids::FB_GRIPPER,
            Feedback::HighSpeed(h) => ids::HIGH_SPEED_1 + u16::from(h.motor.clamp(1, 6) - 1),
            Feedback::LowSpeed(l) => ids::LOW_SPEED_1 + u16::from(l.motor.clamp(1, 6) - 1),
            Feedback::MotorAngleLimitMaxSpd(_) => ids::MOTOR_ANGLE_LIMIT_MAX_SPD,
            Feedback::MotorMaxAccLimit { .. } => ids::MOTOR_MAX_ACC_LIMIT,
            Feedback::InstructionResponse { .. } => ids::INSTRUCTION_RESPONSE,
            Feedback::Firmware { .. } => ids::FIRMWARE,
            Feedback::Linkage(c) => c.id(),
        }
    }

    /// The frame the arm would send (8 bytes, unused bytes 0).
    pub fn encode(&self) -> CanFrame {
        let mut d = [0u8; 8];
        match *self {
            Feedback::Status(s) => {
                d[..6].copy_from_slice(&[
                    s.ctrl_mode,
                    s.arm_status,
                    s.mode_feed,
                    s.teach_status,
                    s.motion_status,
                    s.trajectory_num,
                ]);
                put_u16(&mut d, 6, s.err_code);
            }
            Feedback::EndPoseXY {
                x_axis: a,
                y_axis: b,
            }
            | Feedback::EndPoseZRX {
                z_axis: a,
                rx_axis: b,
            }
            | Feedback::EndPoseRYRZ {
                ry_axis: a,
                rz_axis: b,
            }
            | Feedback::Joint12 {
                joint_1: a,
                joint_2: b,
            }
            | Feedback::Joint34 {
                joint_3: a,
                joint_4: b,
            }
            | Feedback::Joint56 {
                joint_5: a,
                joint_6: b,
            } => {
                put_i32(&mut d, 0, a);
                put_i32(&mut d, 4, b);
            }
            Feedback::Gripper(g) => {
                put_i32(&mut d, 0, g.grippers_angle);
                d[4..6].copy_from_slice(&g.grippers_effort.to_be_bytes());
                d[6] = g.status_code;
            }
            Feedback::HighSpeed(h) => {
                d[0..2].copy_from_slice(&h.motor_speed.to_be_bytes());
                d[2..4].copy_from_slice(&h.current.to_be_bytes());
                put_i32(&mut d, 4, h.pos);
            }
            Feedback::LowSpeed(l) => {
                put_u16(&mut d, 0, l.vol);
                d[2..4].copy_from_slice(&l.foc_temp.to_be_bytes());
                d[4] = l.motor_temp as u8;
                d[5] = l.foc_status_code;
                put_u16(&mut d, 6, l.bus_current);
            }
            Feedback::MotorAngleLimitMaxSpd(m) => {
                d[0] = m.motor_num;
                d[1..3].copy_from_slice(&m.max_angle_limit.to_be_bytes());
                d[3..5].copy_from_slice(&m.min_angle_limit.to_be_bytes());
                d[5..7].copy_from_slice(&m.max_joint_spd.to_be_bytes());
            }
            Feedback::MotorMaxAccLimit {
                joint_motor_num,
                max_joint_acc,
            } => {
                d[0] = joint_motor_num;
                d[1..3].copy_from_slice(&max_joint_acc.to_be_bytes());
            }
            Feedback::InstructionResponse {
                instruction_index,
                is_set_zero_successfully,
            } => {
                d[0] = instruction_index;
                d[1] = is_set_zero_successfully;
            }
            Feedback::Firmware { data, len } => {
                return CanFrame::with_len(ids::FIRMWARE, data, len)
            }
            Feedback::Linkage(c) => return c.encode(),
        }
        CanFrame::full(self.id(), d)
    }

    /// snake_case name used as `kind` in JSON.
    pub fn kind(&self) -> &'static str {
        match self {
            Feedback::Status(_) => "arm_status",
            Feedback::EndPoseXY { .. } => "end_pose_xy",
            Feedback::EndPoseZRX { .. } => "end_pose_z_rx",
            Feedback::EndPoseRYRZ { .. } => "end_pose_ry_rz",
            Feedback::Joint12 { .. } => "joint_feedback_12",
            Feedback::Joint34 { .. } => "joint_feedback_34",
            Feedback::Joint56 { .. } => "joint_feedback_56",
            Feedback::Gripper(_) => "gripper_feedback",
            Feedback::HighSpeed(_) => "motor_high_speed",
            Feedback::LowSpeed(_) => "motor_low_speed",
            Feedback::MotorAngleLimitMaxSpd(_) => "motor_angle_limit_max_spd",
            Feedback::MotorMaxAccLimit { .. } => "motor_max_acc_limit",
            Feedback::InstructionResponse { .. } => "instruction_response",
            Feedback::Firmware { .. } => "firmware",
            Feedback::Linkage(c) => c.kind(),
        }
    }

    /// `{id, kind, …fields}` with piper_sdk field names, SDK units, and the
    /// SDK's names for enum values and status bits.
    pub fn to_json(&self) -> Value {
        if let Feedback::Linkage(c) = self {
            let mut v = c.to_json();
            if let Value::Object(m) = &mut v {
                m.insert("direction".into(), "linkage_feedback".into());
            }
            return v;
        }
        let mut m = Map::new();
        m.insert("id".into(), hex_id(self.id()).into());
        m.insert("kind".into(), self.kind().into());
        m.insert("direction".into(), "feedback".into());
        let fields = match *self {
            Feedback::Status(s) => status_json(&s),
            Feedback::EndPoseXY { x_axis, y_axis } => json!({"X_axis": x_axis, "Y_axis": y_axis}),
            Feedback::EndPoseZRX { z_axis, rx_axis } => {
                json!({"Z_axis": z_axis, "RX_axis": rx_axis})
            }
            Feedback::EndPoseRYRZ { ry_axis, rz_axis } => {
                json!({"RY_axis": ry_axis, "RZ_axis": rz_axis})
            }
            Feedback::Joint12 { joint_1, joint_2 } => {
                json!({"joint_1": joint_1, "joint_2": joint_2})
            }
            Feedback::Joint34 { joint_3, joint_4 } => {
                json!({"joint_3": joint_3, "joint_4": joint_4})
            }
            Feedback::Joint56 { joint_5, joint_6 } => {
                json!({"joint_5": joint_5, "joint_6": joint_6})
            }
            Feedback::Gripper(g) => json!({
                "grippers_angle": g.grippers_angle, "grippers_effort": g.grippers_effort,
                "status_code": g.status_code,
                "foc_status": bits_json(g.status_code, &GRIPPER_BITS),
            }),
            Feedback::HighSpeed(h) => json!({
                "motor": h.motor, "motor_speed": h.motor_speed, "current": h.current,
                "pos": h.pos, "effort": h.effort(),
            }),
            Feedback::LowSpeed(l) => json!({
                "motor": l.motor, "vol": l.vol, "foc_temp": l.foc_temp, "motor_temp": l.motor_temp,
                "foc_status_code": l.foc_status_code, "bus_current": l.bus_current,
                "foc_status": bits_json(l.foc_status_code, &DRIVER_BITS),
            }),
            Feedback::MotorAngleLimitMaxSpd(a) => json!({
                "motor_num": a.motor_num, "max_angle_limit": a.max_angle_limit,
                "min_angle_limit": a.min_angle_limit, "max_joint_spd": a.max_joint_spd,
            }),
            Feedback::MotorMaxAccLimit {
                joint_motor_num,
                max_joint_acc,
            } => json!({
                "joint_motor_num": joint_motor_num, "max_joint_acc": max_joint_acc,
            }),
            Feedback::InstructionResponse {
                instruction_index,
                is_set_zero_successfully,
            } => json!({
                "instruction_index": instruction_index,
                "is_set_zero_successfully": is_set_zero_successfully,
            }),
            Feedback::Firmware { data, len } => {
                let bytes = &data[..usize::from(len.min(8))];
                json!({
                    "data": bytes.iter().map(|b| format!("{b:02X}")).collect::<String>(),
                    "text": String::from_utf8_lossy(bytes),
                })
            }
            Feedback::Linkage(_) => json!({}),
        };
        if let Value::Object(f) = fields {
            m.extend(f);
        }
        Value::Object(m)
    }
}

const GRIPPER_BITS: [&str; 8] = [
    "voltage_too_low",
    "motor_overheating",
    "driver_overcurrent",
    "driver_overheating",
    "sensor_status",
    "driver_error_status",
    "driver_enable_status",
    "homing_status",
];

const DRIVER_BITS: [&str; 8] = [
    "voltage_too_low",
    "motor_overheating",
    "driver_overcurrent",
    "driver_overheating",
    "collision_status",
    "driver_error_status",
    "driver_enable_status",
    "stall_status",
];

fn bits_json(code: u8, names: &[&str; 8]) -> Value {
    let m: Map<String, Value> = names
        .iter()
        .enumerate()
        .map(|(i, n)| ((*n).to_string(), Value::Bool(code & (1 << i) != 0)))
        .collect();
    Value::Object(m)
}

/// piper_sdk `ArmMsgFeedbackStatusEnum` names; values it lacks are "UNKNOWN".
fn enum_name(table: &[&'static str], v: u8) -> &'static str {
    table.get(usize::from(v)).copied().unwrap_or("UNKNOWN")
}

/// SDK names of [`ArmStatus::ctrl_mode`] values, by value.
pub const CTRL_MODE_NAMES: [&str; 8] = [
    "STANDBY",
    "CAN_CTRL",
    "TEACHING_MODE",
    "ETHERNET_CONTROL_MODE",
    "WIFI_CONTROL_MODE",
    "REMOTE_CONTROL_MODE",
    "LINKAGE_TEACHING_INPUT_MODE",
    "OFFLINE_TRAJECTORY_MODE",
];
/// SDK names of [`ArmStatus::arm_status`] values, by value.
pub const ARM_STATUS_NAMES: [&str; 16] = [
    "NORMAL",
    "EMERGENCY_STOP",
    "NO_SOLUTION",
    "SINGULARITY_POINT",
    "TARGET_POS_EXCEEDS_LIMIT",
    "JOINT_COMMUNICATION_ERR",
    "JOINT_BRAKE_NOT_RELEASED",
    "COLLISION_OCCURRED",
    "OVERSPEED_DURING_TEACHING_DRAG",
    "JOINT_STATUS_ERR",
    "OTHER_ERR",
    "TEACHING_RECORD",
    "TEACHING_EXECUTION",
    "TEACHING_PAUSE",
    "MAIN_CONTROLLER_NTC_OVER_TEMPERATURE",
    "RELEASE_RESISTOR_NTC_OVER_TEMPERATURE",
];
/// SDK names of [`ArmStatus::mode_feed`] values, by value.
pub const MODE_FEED_NAMES: [&str; 6] =
    ["MOVE_P", "MOVE_J", "MOVE_L", "MOVE_C", "MOVE_M", "MOVE_CPV"];
/// SDK names of [`ArmStatus::teach_status`] values, by value.
pub const TEACH_STATUS_NAMES: [&str; 8] = [
    "DISABLED",
    "START_RECORDING",
    "STOP_RECORDING",
    "EXECUTE_TRAJECTORY",
    "PAUSE_EXECUTION",
    "RESUME_EXECUTION",
    "TERMINATE_EXECUTION",
    "MOVE_TO_START",
];
/// SDK names of [`ArmStatus::motion_status`] values, by value.
pub const MOTION_STATUS_NAMES: [&str; 2] =
    ["REACH_TARGET_POS_SUCCESSFULLY", "REACH_TARGET_POS_FAILED"];

fn status_json(s: &ArmStatus) -> Value {
    let mut err = Map::new();
    for j in 1..=6u8 {
        err.insert(
            format!("joint_{j}_angle_limit"),
            s.joint_angle_limit(j).into(),
        );
    }
    for j in 1..=6u8 {
        err.insert(
            format!("communication_status_joint_{j}"),
            s.joint_comm_error(j).into(),
        );
    }
    json!({
        "ctrl_mode": s.ctrl_mode, "ctrl_mode_name": enum_name(&CTRL_MODE_NAMES, s.ctrl_mode),
        "arm_status": s.arm_status, "arm_status_name": enum_name(&ARM_STATUS_NAMES, s.arm_status),
        "mode_feed": s.mode_feed, "mode_feed_name": enum_name(&MODE_FEED_NAMES, s.mode_feed),
        "teach_status": s.teach_status, "teach_status_name": enum_name(&TEACH_STATUS_NAMES, s.teach_status),
        "motion_status": s.motion_status,
        "motion_status_name": enum_name(&MOTION_STATUS_NAMES, s.motion_status),
        "trajectory_num": s.trajectory_num,
        "err_code": s.err_code,
        "err_status": Value::Object(err),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn short_and_unknown_frames_are_errors() {
        let f = CanFrame::new(0x2A1, &[1, 0, 1]).unwrap();
        assert_eq!(
            Feedback::decode(&f),
            Err(DecodeError::Short {
                id: 0x2A1,
                len: 3,
                need: 8
            })
        );
        let f = CanFrame::new(0x2A9, &[0; 8]).unwrap();
        assert_eq!(Feedback::decode(&f), Err(DecodeError::UnknownId(0x2A9)));
        // The gripper frame's B7 is reserved: 7 bytes are enough.
        let f = CanFrame::new(0x2A8, &[0; 7]).unwrap();
        assert!(Feedback::decode(&f).is_ok());
    }

    fn any_feedback() -> impl Strategy<Value = Feedback> {
        let i = any::<i32>;
        prop_oneof![
            (any::<[u8; 6]>(), any::<u16>()).prop_map(|(b, e)| Feedback::Status(ArmStatus {
                ctrl_mode: b[0],
                arm_status: b[1],
                mode_feed: b[2],
                teach_status: b[3],
                motion_status: b[4],
                trajectory_num: b[5],
                err_code: e
            })),
            (i(), i()).prop_map(|(a, b)| Feedback::EndPoseXY {
                x_axis: a,
                y_axis: b
            }),
            (i(), i()).prop_map(|(a, b)| Feedback::EndPoseZRX {
                z_axis: a,
                rx_axis: b
            }),
            (i(), i()).prop_map(|(a, b)| Feedback::EndPoseRYRZ {
                ry_axis: a,
                rz_axis: b
            }),
            (i(), i()).prop_map(|(a, b)| Feedback::Joint12 {
                joint_1: a,
                joint_2: b
            }),
            (i(), i()).prop_map(|(a, b)| Feedback::Joint34 {
                joint_3: a,
                joint_4: b
            }),
            (i(), i()).prop_map(|(a, b)| Feedback::Joint56 {
                joint_5: a,
                joint_6: b
            }),
            (i(), any::<i16>(), any::<u8>()).prop_map(|(a, e, s)| Feedback::Gripper(
                GripperFeedback {
                    grippers_angle: a,
                    grippers_effort: e,
                    status_code: s
                }
            )),
            (1u8..=6, any::<i16>(), any::<i16>(), i()).prop_map(
                |(m, s, c, p)| Feedback::HighSpeed(HighSpeed {
                    motor: m,
                    motor_speed: s,
                    current: c,
                    pos: p
                })
            ),
            (
                1u8..=6,
                any::<u16>(),
                any::<i16>(),
                any::<i8>(),
                any::<u8>(),
                any::<u16>()
            )
                .prop_map(|(m, v, ft, mt, st, bc)| Feedback::LowSpeed(LowSpeed {
                    motor: m,
                    vol: v,
                    foc_temp: ft,
                    motor_temp: mt,
                    foc_status_code: st,
                    bus_current: bc
                })),
            (any::<u8>(), any::<i16>(), any::<i16>(), any::<u16>()).prop_map(|(n, a, b, s)| {
                Feedback::MotorAngleLimitMaxSpd(MotorAngleLimitMaxSpd {
                    motor_num: n,
                    max_angle_limit: a,
                    min_angle_limit: b,
                    max_joint_spd: s,
                })
            }),
            (any::<u8>(), any::<u16>()).prop_map(|(n, a)| Feedback::MotorMaxAccLimit {
                joint_motor_num: n,
                max_joint_acc: a
            }),
            (any::<u8>(), any::<u8>()).prop_map(|(a, b)| Feedback::InstructionResponse {
                instruction_index: a,
                is_set_zero_successfully: b
            }),
            (any::<[u8; 8]>(), 0u8..=8).prop_map(|(d, n)| {
                let mut data = [0u8; 8];
                data[..usize::from(n)].copy_from_slice(&d[..usize::from(n)]);
                Feedback::Firmware { data, len: n }
            }),
            (i(), i()).prop_map(|(a, b)| Feedback::Linkage(Command::JointCtrl34 {
                joint_3: a,
                joint_4: b
            })),
        ]
    }

    proptest! {
        #[test]
        fn encode_decode_round_trip(fb in any_feedback()) {
            prop_assert_eq!(Feedback::decode(&fb.encode()), Ok(fb));
        }

        #[test]
        fn decode_never_panics(id in 0u16..=0x7FF, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let f = CanFrame::new(id, &data).unwrap();
            if let Ok(fb) = Feedback::decode(&f) {
                let _ = fb.to_json();
            }
        }
    }
}
