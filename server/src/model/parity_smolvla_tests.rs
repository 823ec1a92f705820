//! Parity with LeRobot 0.6.1's SmolVLA (`policies/smolvla`) on a tiny
//! random model built by `SmolVLAPolicy` itself, every weight (norms
//! included) re-randomised (`tests/reference/make_fixtures_smolvla.py`).
//! Same tolerance as pi0's parity.

use super::batch_file::read_batch;
use super::config::{HistoryConfig, Policy};
use super::lerobot::rows_from_batch;
use super::parity_tests::{check_training_loss, max_abs_diff, valid_rows};
use super::pi0::Trace;
use super::{Kernels, LoadedCheckpoint};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::PathBuf;

const TOL: f32 = 2e-5;

fn fixture_dir() -> PathBuf {
    named_fixture("smolvla_tiny")
}

fn named_fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(name)
}

fn expected() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture_dir().join("expected.safetensors"), &Device::Cpu)
        .expect("expected.safetensors")
}

fn inputs() -> HashMap<String, Tensor> {
    read_batch(&fixture_dir().join("inputs.safetensors"), &Device::Cpu).expect("inputs")
}

fn checkpoint() -> LoadedCheckpoint {
    LoadedCheckpoint::load(
        &fixture_dir().join("checkpoint"),
        &Device::Cpu,
        Kernels::Fast,
    )
    .expect("load the smolvla checkpoint")
}

#[test]
fn smolvla_actions_match_lerobot() {
    let ckpt = checkpoint();
    let spec = ckpt.model.spec();
    assert_eq!(spec.policy, Policy::SmolVla);
    assert_eq!((spec.image_size, spec.max_tokens, spec.steps), (64, 48, 10));
    let want = expected();
    let rows = rows_from_batch(spec, &inputs(), 0).unwrap();
    let mut trace = Trace::default();
    let (actions, _) = ckpt.model.sample_actions(&rows, Some(&mut trace)).unwrap();

    let mask = &want["prefix_pad_masks"];
    let ours = trace.prefix_embeddings.unwrap();
    let kv0 = trace.prefix_kv_layer0.unwrap();
    let mut worst: Vec<(String, f32)> = Vec::new();
    for b in 0..2 {
        let w = valid_rows(&want["prefix_embs"], mask, b, 1);
        let n = w.dim(0).unwrap();
        let d = max_abs_diff(&ours.get(b).unwrap().narrow(0, 0, n).unwrap(), &w);
        worst.push((format!("prefix_embs row {b}"), d));
        for (name, t) in [("prefix_k_layer0", &kv0.k), ("prefix_v_layer0", &kv0.v)] {
            let w = valid_rows(&want[name], mask, b, 2);
            let d = max_abs_diff(&t.get(b).unwrap().narrow(1, 0, n).unwrap(), &w);
            worst.push((format!("{name} row {b}"), d));
        }
    }
    assert_eq!(trace.velocities.len(), 10, "one velocity per Euler step");
    for k in 0..10 {
        let name = format!("velocity_step_{k}");
        worst.push((
            name.clone(),
            max_abs_diff(&trace.velocities[k], &want[&name]),
        ));
    }
    worst.push((
        "actions_padded".into(),
        max_abs_diff(&actions, &want["actions_padded"]),
    ));
    worst.push((
        "actions".into(),
        max_abs_diff(&actions.narrow(2, 0, 7).unwrap(), &want["actions"]),
    ));
    for (name, d) in &worst {
        eprintln!("smolvla parity: {name}: max |Δ| = {d:.3e}");
    }
    for (name, d) in &worst {
        assert!(*d <= TOL, "{name}: max |Δ| {d} > {TOL}");
    }
}

/// Real-time chunking on SmolVLA: LeRobot's six guided cases through the
/// shared Euler loop.
/// SmolVLA's flow-matching loss (`SmolVLAPolicy.forward` with the
/// fixture's noise and times) with the training kernels: the one pass that
/// `fibvla train` differentiates.
#[test]
fn smolvla_training_loss_matches_lerobot() {
    check_training_loss(&fixture_dir(), "smolvla");
}

/// An expert half as deep as the VLM (`num_expert_layers` 2 of 4,
/// `self_attn_every_n_layers` 4): expert layer `e` runs beside VLM layer
/// `2e` and the action tokens pass the odd VLM layers unchanged. Actions,
/// every Euler step's velocity and the training loss match LeRobot's.
#[test]
fn a_shallower_smolvla_expert_matches_lerobot() {
    let ckpt = check_variant("smolvla_tiny_expert2", "smolvla expert2");
    assert_eq!(ckpt.model.spec().config.dims.expert.depth, 2);
}

/// `add_image_special_tokens`: each camera's tokens between
/// `<fake_token_around_image><global-img>` and `<fake_token_around_image>`,
/// their ids looked up in the checkpoint's tokenizer.json by name.
#[test]
fn smolvla_image_special_tokens_match_lerobot() {
    let ckpt = check_variant("smolvla_tiny_special", "smolvla special tokens");
    assert!(ckpt.model.spec().config.smol.unwrap().image_special_tokens);
}

/// A fixture written with one of the script's variant options: actions,
/// every Euler step's velocity and the training loss against LeRobot's.
fn check_variant(name: &str, label: &str) -> LoadedCheckpoint {
    let dir = named_fixture(name);
    let ckpt =
        LoadedCheckpoint::load(&dir.join("checkpoint"), &Device::Cpu, Kernels::Fast).unwrap();
    let want =
        candle_core::safetensors::load(dir.join("expected.safetensors"), &Device::Cpu).unwrap();
    let inputs = read_batch(&dir.join("inputs.safetensors"), &Device::Cpu).unwrap();
    let rows = rows_from_batch(ckpt.model.spec(), &inputs, 0).unwrap();
    let mut trace = Trace::default();
    let (actions, _) = ckpt.model.sample_actions(&rows, Some(&mut trace)).unwrap();
    let mut worst = vec![(
        "actions_padded".to_string(),
        max_abs_diff(&actions, &want["actions_padded"]),
    )];
    for (k, v) in trace.velocities.iter().enumerate() {
        let name = format!("velocity_step_{k}");
        worst.push((name.clone(), max_abs_diff(v, &want[&name])));
    }
    for (name, d) in &worst {
        eprintln!("{label} parity: {name}: max |Δ| = {d:.3e}");
        assert!(*d <= TOL, "{name}: max |Δ| {d} > {TOL}");
    }
    check_training_loss(&dir, label);
    ckpt
}

#[test]
fn smolvla_rtc_actions_match_lerobot() {
    super::parity_tests::check_rtc(
        &checkpoint(),
        &inputs(),
        &expected()["actions"],
        &fixture_dir(),
    );
}

/// Rows batched together (different prefix lengths) give each row's
/// single-request actions.
#[test]
fn smolvla_batch_matches_single() {
    let ckpt = checkpoint();
    let rows = rows_from_batch(ckpt.model.spec(), &inputs(), 0).unwrap();
    let (both, _) = ckpt.model.sample_actions(&rows, None).unwrap();
    for b in 0..2 {
        let (one, _) = ckpt.model.sample_actions(&rows[b..b + 1], None).unwrap();
        let d = max_abs_diff(&one.get(0).unwrap(), &both.get(b).unwrap());
        assert!(d <= 1e-5, "row {b}: batch vs single max |Δ| {d}");
    }
}

/// The loader expects exactly LeRobot's smolvla_base parameters (LeRobot on
/// torch's meta device, SmolVLM2-500M's published sizes) minus the unused
/// lm_head, and the built-in SmolVLM2-500M configuration gives them.
#[test]
fn smolvla_full_size_manifest_matches_lerobot() {
    use super::smolvla::{config::dims_for, manifest, VlmConfig, LM_HEAD};
    use super::weights::policy_name;
    let text =
        std::fs::read_to_string(fixture_dir().join("../smolvla_full_manifest.json")).unwrap();
    let entries: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    assert_eq!(entries.len(), 500);
    let mut lerobot: Vec<(String, Vec<usize>)> = entries
        .iter()
        .map(|e| {
            let name = policy_name(Policy::SmolVla, e["name"].as_str().unwrap());
            let shape = e["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            (name, shape)
        })
        .filter(|(n, _)| n != LM_HEAD)
        .collect();
    lerobot.sort();
    // LeRobot's defaults: the config.json of smolvla_base names nothing else.
    let raw = serde_json::json!({"type": "smolvla"});
    let mut pi0: super::config::Pi0Config = serde_json::from_value(raw.clone()).unwrap();
    let (dims, smol) = dims_for(&VlmConfig::smolvlm2_500m(), &raw, &mut pi0).unwrap();
    assert_eq!(dims.image_size, 512);
    let mut ours: Vec<(String, Vec<usize>)> =
        manifest(&dims, &smol, &HistoryConfig::default(), 1, (32, 32))
            .into_iter()
            .map(|p| (p.name, p.shape))
            .collect();
    ours.sort();
    assert_eq!(ours.len(), 499);
    assert_eq!(ours, lerobot);
    let params: usize = entries
        .iter()
        .map(|e| {
            e["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .product::<usize>()
        })
        .sum();
    assert_eq!(params, 450_046_176);
}

/// Expert depths LeRobot cannot run are refused by name: one that does not
/// divide the VLM's, and a self-attention VLM layer with no expert layer
/// beside it (LeRobot's denoising step fails there).
#[test]
fn an_expert_depth_lerobot_cannot_run_is_refused() {
    for (key, value, says) in [
        ("num_expert_layers", 3, "must divide num_vlm_layers 4"),
        ("self_attn_every_n_layers", 3, "VLM layer 3 self-attends"),
    ] {
        let dir = copied_checkpoint("smolvla_tiny_expert2");
        let config = dir.path().join("config.json");
        let mut raw: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&config).unwrap()).unwrap();
        raw[key] = value.into();
        std::fs::write(&config, raw.to_string()).unwrap();
        let err = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast)
            .err()
            .expect("refused")
            .to_string();
        assert!(err.contains(says), "{key} = {value}: {err}");
    }
}

/// Without the marks' ids the checkpoint still loads (a tokenizer may come
/// with `--tokenizer`), and the first request names what is missing; a
/// tokenizer that lacks a mark is refused at load, naming it.
#[test]
fn image_special_tokens_without_their_ids_are_named() {
    let dir = copied_checkpoint("smolvla_tiny_special");
    let tokenizer = dir.path().join("tokenizer.json");
    let named = std::fs::read(&tokenizer).unwrap();
    std::fs::remove_file(&tokenizer).unwrap();
    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let inputs = read_batch(
        &named_fixture("smolvla_tiny_special").join("inputs.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let rows = rows_from_batch(ckpt.model.spec(), &inputs, 0).unwrap();
    let err = ckpt
        .model
        .sample_actions(&rows, None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("<fake_token_around_image>") && err.contains("--tokenizer"),
        "{err}"
    );

    let given = tempfile::tempdir().unwrap();
    std::fs::write(given.path().join("tokenizer.json"), &named).unwrap();
    let ckpt = ckpt
        .with_tokenizer(&given.path().join("tokenizer.json"))
        .unwrap();
    ckpt.model.sample_actions(&rows, None).unwrap();

    std::fs::write(&tokenizer, super::text::byte_level_tokenizer_json()).unwrap();
    let err = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("no token <fake_token_around_image>"), "{err}");
}

/// Prompt tokens as LeRobot's SmolVLA preprocessor makes them (its newline
/// and tokenizer steps, `make_fixtures_smolvla.py --tokenizer-cases`) with
/// a SmolLM2-like byte-level BPE tokenizer: a trailing newline added once,
/// no BOS, right padding, truncation at `tokenizer_max_length`.
#[test]
fn smolvla_prompt_tokens_match_lerobot() {
    let dir = named_fixture("smolvla_tokenizer");
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let max_len = cases["tokenizer_step"]["max_length"].as_u64().unwrap() as usize;
    let tok = super::text::PromptTokenizer::load(&dir.join("tokenizer.json"), max_len)
        .unwrap()
        .for_policy(Policy::SmolVla);
    let cases = cases["cases"].as_array().unwrap();
    assert!(cases.len() >= 6);
    for case in cases {
        let task = case["task"].as_str().unwrap();
        let ids: Vec<u64> = serde_json::from_value(case["tokens"].clone()).unwrap();
        let mask: Vec<bool> = serde_json::from_value(case["attention_mask"].clone()).unwrap();
        let want: Vec<u32> = ids
            .iter()
            .zip(&mask)
            .filter(|(_, &m)| m)
            .map(|(&t, _)| t as u32)
            .collect();
        assert_eq!(tok.encode(task).unwrap(), want, "{task:?}");
    }
}

/// A fixture's checkpoint copied into a temporary directory to edit.
fn copied_checkpoint(name: &str) -> tempfile::TempDir {
    let from = named_fixture(name).join("checkpoint");
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(&from).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
    }
    dir
}
