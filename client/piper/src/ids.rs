//! CAN identifiers of the Piper protocol (piper_sdk `CanIDPiper`, protocol V2).

// Host → arm.
pub const MOTION_CTRL_1: u16 = 0x150;
pub const MOTION_CTRL_2: u16 = 0x151;
pub const END_POSE_XY: u16 = 0x152;
pub const END_POSE_Z_RX: u16 = 0x153;
pub const END_POSE_RY_RZ: u16 = 0x154;
pub const JOINT_CTRL_12: u16 = 0x155;
pub const JOINT_CTRL_34: u16 = 0x156;
pub const JOINT_CTRL_56: u16 = 0x157;
pub const MOVE_C_POINT: u16 = 0x158;
pub const GRIPPER_CTRL: u16 = 0x159;
/// 0x15A..=0x15F: MIT control of joint 1..=6.
pub const JOINT_MIT_CTRL_1: u16 = 0x15A;
pub const JOINT_MIT_CTRL_6: u16 = 0x15F;
pub const MASTER_SLAVE_CONFIG: u16 = 0x470;
pub const MOTOR_ENABLE: u16 = 0x471;
pub const SEARCH_MOTOR_LIMITS: u16 = 0x472;
/// Request (host → arm, `01 00…`) and answer (arm → host) share this id.
pub const FIRMWARE: u16 = 0x4AF;

// Arm → host.
pub const STATUS: u16 = 0x2A1;
pub const FB_END_POSE_XY: u16 = 0x2A2;
pub const FB_END_POSE_Z_RX: u16 = 0x2A3;
pub const FB_END_POSE_RY_RZ: u16 = 0x2A4;
pub const FB_JOINT_12: u16 = 0x2A5;
pub const FB_JOINT_34: u16 = 0x2A6;
pub const FB_JOINT_56: u16 = 0x2A7;
pub const FB_GRIPPER: u16 = 0x2A8;
/// 0x251..=0x256: high-speed driver feedback of motor 1..=6.
pub const HIGH_SPEED_1: u16 = 0x251;
pub const HIGH_SPEED_6: u16 = 0x256;
/// 0x261..=0x266: low-speed driver feedback of motor 1..=6.
pub const LOW_SPEED_1: u16 = 0x261;
pub const LOW_SPEED_6: u16 = 0x266;
pub const MOTOR_ANGLE_LIMIT_MAX_SPD: u16 = 0x473;
pub const INSTRUCTION_RESPONSE: u16 = 0x476;
pub const MOTOR_MAX_ACC_LIMIT: u16 = 0x47C;
