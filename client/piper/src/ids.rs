//! CAN identifiers of the Piper protocol (piper_sdk `CanIDPiper`, protocol V2).

// Host → arm.
/// [`MotionCtrl_1`](crate::command::MotionCtrl1): emergency stop, trajectory, drag-teach.
pub const MOTION_CTRL_1: u16 = 0x150;
/// [`MotionCtrl_2`](crate::command::MotionCtrl2): control mode, move mode, speed.
pub const MOTION_CTRL_2: u16 = 0x151;
/// End-pose target X, Y.
pub const END_POSE_XY: u16 = 0x152;
/// End-pose target Z, RX.
pub const END_POSE_Z_RX: u16 = 0x153;
/// End-pose target RY, RZ.
pub const END_POSE_RY_RZ: u16 = 0x154;
/// Joint targets 1 and 2.
pub const JOINT_CTRL_12: u16 = 0x155;
/// Joint targets 3 and 4.
pub const JOINT_CTRL_34: u16 = 0x156;
/// Joint targets 5 and 6.
pub const JOINT_CTRL_56: u16 = 0x157;
/// MOVE C point index (start, middle, end).
pub const MOVE_C_POINT: u16 = 0x158;
/// Gripper stroke/effort command.
pub const GRIPPER_CTRL: u16 = 0x159;
/// 0x15A..=0x15F: MIT control of joint 1..=6.
pub const JOINT_MIT_CTRL_1: u16 = 0x15A;
/// Last MIT control id (joint 6).
pub const JOINT_MIT_CTRL_6: u16 = 0x15F;
/// Leader/follower (linkage) configuration.
pub const MASTER_SLAVE_CONFIG: u16 = 0x470;
/// Enable/disable joint motors.
pub const MOTOR_ENABLE: u16 = 0x471;
/// Query a motor's angle/speed or acceleration limits.
pub const SEARCH_MOTOR_LIMITS: u16 = 0x472;
/// Request (host → arm, `01 00…`) and answer (arm → host) share this id.
pub const FIRMWARE: u16 = 0x4AF;

// Arm → host.
/// Arm status: control mode, arm state, error bits.
pub const STATUS: u16 = 0x2A1;
/// End-pose feedback X, Y.
pub const FB_END_POSE_XY: u16 = 0x2A2;
/// End-pose feedback Z, RX.
pub const FB_END_POSE_Z_RX: u16 = 0x2A3;
/// End-pose feedback RY, RZ.
pub const FB_END_POSE_RY_RZ: u16 = 0x2A4;
/// Joint angle feedback 1 and 2.
pub const FB_JOINT_12: u16 = 0x2A5;
/// Joint angle feedback 3 and 4.
pub const FB_JOINT_34: u16 = 0x2A6;
/// Joint angle feedback 5 and 6.
pub const FB_JOINT_56: u16 = 0x2A7;
/// Gripper stroke, effort and status feedback.
pub const FB_GRIPPER: u16 = 0x2A8;
/// 0x251..=0x256: high-speed driver feedback of motor 1..=6.
pub const HIGH_SPEED_1: u16 = 0x251;
/// Last high-speed feedback id (motor 6).
pub const HIGH_SPEED_6: u16 = 0x256;
/// 0x261..=0x266: low-speed driver feedback of motor 1..=6.
pub const LOW_SPEED_1: u16 = 0x261;
/// Last low-speed feedback id (motor 6).
pub const LOW_SPEED_6: u16 = 0x266;
/// Answer to a 0x472 limits query: angle limits and max speed.
pub const MOTOR_ANGLE_LIMIT_MAX_SPD: u16 = 0x473;
/// The arm's acknowledgement of a setting instruction.
pub const INSTRUCTION_RESPONSE: u16 = 0x476;
/// Answer to a 0x472 limits query: max acceleration.
pub const MOTOR_MAX_ACC_LIMIT: u16 = 0x47C;
