//! What the Piper hardware allows, as the SDK states it. A leaf: the safety
//! filter, the simulator and the config defaults all read these, so they must
//! not live in any module that reads those.

/// Lower SDK joint limits (deg): J1 ±150°, J2 0…180°, J3 −170…0°, J4 ±100°, J5 ±70°, J6 ±120°.
pub const SDK_JOINT_MIN_DEG: [f64; 6] = [-150.0, 0.0, -170.0, -100.0, -70.0, -120.0];
/// Upper ends of [`SDK_JOINT_MIN_DEG`]'s ranges (deg).
pub const SDK_JOINT_MAX_DEG: [f64; 6] = [150.0, 180.0, 0.0, 100.0, 70.0, 120.0];
/// Gripper stroke range, m.
pub const SDK_GRIPPER_MAX_M: f64 = 0.07;

/// The state/action layout per arm: six joints (rad) then the gripper (m).
pub const ARM_DOF: usize = 7;
