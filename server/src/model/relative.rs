//! Relative actions (`HistoryConfig::relative_actions`): the model predicts
//! each action as an offset from the state it was planned from, in the dims
//! the state and the action share (the first `min(state, action)` ones, as
//! openpi's delta-action transform does for joint positions). The trainer
//! converts its targets with [`to_relative`]; the engine undoes it with
//! [`to_absolute`] after unnormalising.

/// `action[i] −= state[i]` for the shared dims.
pub fn to_relative(action: &mut [f32], state: &[f32]) {
    for (a, s) in action.iter_mut().zip(state) {
        *a -= s;
    }
}

/// `action[i] += state[i]` for the shared dims.
pub fn to_absolute(action: &mut [f32], state: &[f32]) {
    for (a, s) in action.iter_mut().zip(state) {
        *a += s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn only_shared_dims_move() {
        let mut a = [1.0f32, 2.0, 3.0];
        to_relative(&mut a, &[0.5, 0.5]);
        assert_eq!(a, [0.5, 1.5, 3.0], "the gripper dim has no state");
        let mut a = [1.0f32];
        to_absolute(&mut a, &[0.25, 9.0]);
        assert_eq!(a, [1.25]);
    }

    proptest! {
        /// Converting back recovers the action to within one rounding of
        /// each sum (exactly when the numbers are dyadic).
        #[test]
        fn round_trip(a in prop::collection::vec(-4f32..4.0, 1..8),
                      s in prop::collection::vec(-4f32..4.0, 0..8)) {
            let mut r = a.clone();
            to_relative(&mut r, &s);
            to_absolute(&mut r, &s);
            for (x, y) in r.iter().zip(&a) {
                prop_assert!((x - y).abs() <= 4.0 * f32::EPSILON * 8.0);
            }
        }
    }
}
