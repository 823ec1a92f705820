//! pi0.5's prompt, as LeRobot's `Pi05PrepareStateTokenizerProcessorStep`
//! writes it: the normalised state (already in [−1, 1] by the QUANTILES
//! normaliser) discretised into 256 bins and written into the text,
//! `"Task: {task}, State: {bins};\nAction: "`. The model itself is
//! [`Pi0Model`](super::pi0::Pi0Model) with [`Policy::Pi05`](super::Policy).

/// Bins of the state: LeRobot's `np.digitize(x, linspace(−1, 1, 257)[:−1]) − 1`.
pub const STATE_BINS: usize = 256;

/// One state value's bin: the number of left edges `−1 + k/128`
/// (k = 0..256) at or below `x`, minus one. So −1 below the range, 255 from
/// `1 − 1/128` up, and, as NumPy's digitize, 255 for NaN. The edges are
/// compared in f64 as NumPy does (exact: they are dyadic).
pub fn state_bin(x: f32) -> i32 {
    if x.is_nan() {
        return STATE_BINS as i32 - 1;
    }
    let x = x as f64;
    let step = 2.0 / STATE_BINS as f64;
    let below = (0..STATE_BINS)
        .take_while(|&k| -1.0 + k as f64 * step <= x)
        .count();
    below as i32 - 1
}

/// LeRobot's task cleaning: trimmed, `_` and newlines as spaces.
pub fn clean_task(task: &str) -> String {
    task.trim().replace(['_', '\n'], " ")
}

/// The full pi0.5 prompt for a task and a normalised state.
pub fn prompt(task: &str, normalized_state: &[f32]) -> String {
    prompt_with_history(task, normalized_state, &[])
}

/// One state's bins, space-separated.
fn bins(normalized_state: &[f32]) -> String {
    let bins: Vec<String> = normalized_state
        .iter()
        .map(|&x| state_bin(x).to_string())
        .collect();
    bins.join(" ")
}

/// pi0.5's prompt with FibVLA's state history: after LeRobot's current
/// state, each past state at offset k as `, State -k: {bins}`, in the
/// sampling set's order. Text rather than a learned token: pi0.5 was
/// trained to read states as discretised text, so a fine-tune starts from
/// weights that already read this format, and no parameter is added. With
/// no past states it is LeRobot's prompt exactly.
pub fn prompt_with_history(task: &str, current: &[f32], past: &[(u32, &[f32])]) -> String {
    let mut text = format!("Task: {}, State: {}", clean_task(task), bins(current));
    for (k, state) in past {
        text.push_str(&format!(", State -{k}: {}", bins(state)));
    }
    text.push_str(";\nAction: ");
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn past_states_follow_the_current_one() {
        let p = prompt_with_history(
            "pick_up",
            &[0.0, -1.0],
            &[(1, &[1.0, 0.5]), (3, &[-2.0, 0.0])],
        );
        assert_eq!(
            p,
            "Task: pick up, State: 128 0, State -1: 255 192, State -3: -1 128;\nAction: "
        );
        assert_eq!(prompt_with_history("a", &[0.0], &[]), prompt("a", &[0.0]));
    }

    #[test]
    fn bins_at_the_edges() {
        assert_eq!(state_bin(-1.0), 0);
        assert_eq!(state_bin(-1.0000001), -1);
        assert_eq!(state_bin(0.0), 128);
        assert_eq!(state_bin(-1e-30), 127);
        assert_eq!(state_bin(0.9921875), 255);
        assert_eq!(state_bin(0.99), 254);
        assert_eq!(state_bin(7.0), 255);
    }

    /// The prompts LeRobot's own preprocessor wrote
    /// (`tests/fixtures/pi05_tiny/meta.json`, `prompt_cases`): the full
    /// pipeline on raw states, and the prompt step on edge states.
    #[test]
    fn prompts_match_lerobot() {
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/fixtures/pi05_tiny/meta.json");
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let cases = meta["prompt_cases"].as_array().unwrap();
        assert!(cases.len() >= 4);
        for case in cases {
            let state: Vec<f32> = case["normalized_state"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect();
            let task = case["task"].as_str().unwrap();
            assert_eq!(prompt(task, &state), case["prompt"].as_str().unwrap());
        }
    }
}
