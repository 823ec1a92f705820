//! SI ↔ SDK integer units, with the SDK demos' conversion factors so that our
//! frames match what `piper_sdk` users put on the bus.

/// 0.001° per radian as the SDK demos write it (`round(rad * 57295.7795)`).
pub const JOINT_UNITS_PER_RAD: f64 = 57295.7795;
/// Gripper stroke: 0.001 mm per metre (`round(m * 1e6)`).
pub const GRIPPER_UNITS_PER_M: f64 = 1e6;

/// Radians → 0.001° (saturating at the i32 range; NaN → 0, callers filter NaN first).
pub fn rad_to_joint_units(rad: f64) -> i32 {
    saturate_i32((rad * JOINT_UNITS_PER_RAD).round())
}

/// 0.001° → radians.
pub fn joint_units_to_rad(units: i32) -> f64 {
    f64::from(units) / JOINT_UNITS_PER_RAD
}

/// Metres → 0.001 mm.
pub fn m_to_gripper_units(m: f64) -> i32 {
    saturate_i32((m * GRIPPER_UNITS_PER_M).round())
}

/// 0.001 mm → metres.
pub fn gripper_units_to_m(units: i32) -> f64 {
    f64::from(units) / GRIPPER_UNITS_PER_M
}

fn saturate_i32(x: f64) -> i32 {
    // `as` saturates and maps NaN to 0, which is what we want here.
    x as i32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_conversion_matches_the_research_vectors() {
        // rad 0.2, -0.2, 0.3, 0.5 → 11459, -11459, 17189, 28648: the
        // `joint-ctrl` arguments of the SDK's TX vectors (vectors.rs).
        assert_eq!(rad_to_joint_units(0.2), 11459);
        assert_eq!(rad_to_joint_units(-0.2), -11459);
        assert_eq!(rad_to_joint_units(0.3), 17189);
        assert_eq!(rad_to_joint_units(0.5), 28648);
        assert_eq!(m_to_gripper_units(0.08), 80000);
        assert_eq!(rad_to_joint_units(f64::INFINITY), i32::MAX);
    }
}
