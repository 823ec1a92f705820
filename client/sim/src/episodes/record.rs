//! Running the expert and writing a dataset directory.

use std::path::Path;

use super::format::{episode_file_name, write_episode};
use super::{
    CameraFrames, DatasetMeta, Episode, EpisodeEntry, EpisodeError, Perturbations, RecordOptions,
    RecordSummary, FORMAT_VERSION, META_FILE,
};
use crate::env::{EnvSpec, Environment, Frame};
use crate::registry::make_env;
use crate::rng::SimRng;

/// The noise stream of an episode's seed (envs use streams 1 and 2).
const NOISE_STREAM: u64 = 100;
/// The push stream: its own, so that turning pushes on leaves the noise
/// draws (and datasets recorded without pushes) as they were.
const PUSH_STREAM: u64 = 101;

/// The push or hold under way in an episode, if any.
struct Perturber {
    opts: Perturbations,
    rng: SimRng,
    offset: Vec<f32>,
    left: usize,
    held: usize,
    /// The previous executed action (empty before the first step).
    last: Vec<f32>,
}

impl Perturber {
    fn new(opts: Perturbations, seed: u64, action_dim: usize) -> Self {
        Self {
            opts,
            rng: SimRng::derive(seed, PUSH_STREAM),
            offset: vec![0.0; action_dim],
            left: 0,
            held: 0,
            last: Vec::with_capacity(action_dim),
        }
    }

    /// Turns this step's `action` into what is executed: the previous one
    /// again during a hold, plus the offset during a push.
    fn apply(&mut self, action: &mut [f32]) {
        self.hold(action);
        self.push(action);
        self.last.clear();
        self.last.extend_from_slice(action);
    }

    fn hold(&mut self, action: &mut [f32]) {
        if self.opts.hold_prob <= 0.0 {
            return;
        }
        let idle = self.left == 0 && self.held == 0;
        if idle && self.rng.unit() < self.opts.hold_prob {
            self.held = self.opts.hold_steps;
        }
        if self.held > 0 {
            self.held -= 1;
            if !self.last.is_empty() {
                action.copy_from_slice(&self.last);
            }
        }
    }

    fn push(&mut self, action: &mut [f32]) {
        if self.opts.push_prob <= 0.0 || self.held > 0 {
            return;
        }
        if self.left == 0 && self.rng.unit() < self.opts.push_prob {
            for o in &mut self.offset {
                *o = self.opts.push_std * self.rng.normal();
            }
            self.left = self.opts.push_steps;
        }
        if self.left > 0 {
            self.left -= 1;
            for (a, o) in action.iter_mut().zip(&self.offset) {
                *a += o;
            }
        }
    }
}

fn contract(spec: &EnvSpec, reason: String) -> EpisodeError {
    EpisodeError::EnvContract {
        env: spec.name.clone(),
        reason,
    }
}

/// Checks that `frame` matches the spec and appends it to the buffers.
fn push_frame(
    spec: &EnvSpec,
    frame: &Frame,
    images: &mut [Vec<u8>],
    state: &mut Vec<f32>,
) -> Result<(), EpisodeError> {
    if frame.state.len() != spec.state_dim || frame.images.len() != spec.cameras.len() {
        return Err(contract(
            spec,
            "frame does not match state_dim / cameras".into(),
        ));
    }
    for ((buf, (name, img)), cam) in images.iter_mut().zip(&frame.images).zip(&spec.cameras) {
        if *name != cam.name || img.dimensions() != (cam.width, cam.height) {
            return Err(contract(
                spec,
                format!("image {name:?} does not match camera {:?}", cam.name),
            ));
        }
        buf.extend_from_slice(img.as_raw());
    }
    state.extend_from_slice(&frame.state);
    Ok(())
}

fn check_noise(noise_std: f32, push: &Perturbations) -> Result<(), EpisodeError> {
    super::check_std("noise_std", noise_std)?;
    push.validate()
}

/// Runs one expert episode in memory. With `noise_std > 0` the executed
/// action is the expert's plus Gaussian noise, and `push` adds its pushes
/// (both deterministic given `seed`), while the recorded action is the
/// clean one.
pub fn record_episode(
    env: &mut dyn Environment,
    seed: u64,
    noise_std: f32,
    push: &Perturbations,
) -> Result<Episode, EpisodeError> {
    check_noise(noise_std, push)?;
    let mut frame = env.reset(seed);
    // After reset: the instruction may be per-episode.
    let spec = env.spec();
    if spec.cameras.is_empty() || spec.max_steps == 0 {
        return Err(contract(
            &spec,
            "needs at least one camera and one step".into(),
        ));
    }
    let mut noise = SimRng::derive(seed, NOISE_STREAM);
    let mut perturber = Perturber::new(*push, seed, spec.action_dim);
    let mut images = vec![Vec::new(); spec.cameras.len()];
    let (mut state, mut action) = (Vec::new(), Vec::new());
    let mut len = 0;
    let mut success = false;
    // An env that never reports `done` is cut at max_steps.
    while len < spec.max_steps {
        push_frame(&spec, &frame, &mut images, &mut state)?;
        let clean = env.expert_action();
        if clean.len() != spec.action_dim || clean.iter().any(|v| !v.is_finite()) {
            return Err(contract(
                &spec,
                "expert action has the wrong length or is not finite".into(),
            ));
        }
        let mut executed: Vec<f32> = if noise_std > 0.0 {
            clean
                .iter()
                .map(|a| a + noise_std * noise.normal())
                .collect()
        } else {
            clean.clone()
        };
        perturber.apply(&mut executed);
        action.extend_from_slice(&clean);
        len += 1;
        let out = env.step(&executed)?;
        success = out.success;
        if out.done {
            break;
        }
        frame = out.frame;
    }
    let mut cameras: Vec<CameraFrames> = spec
        .cameras
        .iter()
        .zip(images)
        .map(|(cam, data)| CameraFrames {
            name: cam.name.clone(),
            width: cam.width,
            height: cam.height,
            data,
        })
        .collect();
    cameras.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Episode {
        env: spec.name,
        instruction: spec.instruction,
        seed,
        success,
        len,
        cameras,
        state_dim: spec.state_dim,
        state,
        action_dim: spec.action_dim,
        action,
    })
}

/// Records `n` expert episodes of a registered environment into `out_dir`.
pub fn record_episodes(
    env_name: &str,
    n: usize,
    seed: u64,
    out_dir: &Path,
    opts: &RecordOptions,
) -> Result<RecordSummary, EpisodeError> {
    let mut env = make_env(env_name, &opts.env)?;
    record_episodes_with(env.as_mut(), n, seed, out_dir, opts, &mut |_, _| {})
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EpisodeError + '_ {
    move |source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Makes `dir` ready for a new dataset: refuses to mix with an existing
/// one unless `overwrite`, in which case the old dataset's files go.
fn prepare_dir(dir: &Path, overwrite: bool) -> Result<(), EpisodeError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let mut old = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let path = entry.map_err(io_err(dir))?.path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        // Leftover `.tmp` files of an interrupted run count as a dataset too.
        let name = name.strip_suffix(".tmp").unwrap_or(name);
        let is_episode = name.starts_with("episode_") && name.ends_with(".safetensors");
        if name == META_FILE || is_episode {
            old.push(path);
        }
    }
    if !old.is_empty() && !overwrite {
        return Err(EpisodeError::DatasetExists {
            path: dir.to_path_buf(),
        });
    }
    for path in old {
        std::fs::remove_file(&path).map_err(io_err(&path))?;
    }
    Ok(())
}

/// Like [`record_episodes`] with a caller-built environment, calling
/// `on_episode(index, &episode)` after each episode is written (progress).
/// `opts.env` is stored in `meta.json` as given.
pub fn record_episodes_with(
    env: &mut dyn Environment,
    n: usize,
    seed: u64,
    out_dir: &Path,
    opts: &RecordOptions,
    on_episode: &mut dyn FnMut(usize, &Episode),
) -> Result<RecordSummary, EpisodeError> {
    if n == 0 {
        return Err(EpisodeError::InvalidOptions(
            "record at least one episode".into(),
        ));
    }
    check_noise(opts.noise_std, &opts.perturbations)?;
    prepare_dir(out_dir, opts.overwrite)?;
    let spec = env.spec();
    let mut entries = Vec::with_capacity(n);
    let mut instructions: Vec<String> = Vec::new();
    let mut frames = 0;
    for i in 0..n {
        let ep_seed = seed.wrapping_add(i as u64);
        let ep = record_episode(env, ep_seed, opts.noise_std, &opts.perturbations)?;
        let file = episode_file_name(i);
        write_episode(&out_dir.join(&file), &ep)?;
        if !instructions.contains(&ep.instruction) {
            instructions.push(ep.instruction.clone());
        }
        frames += ep.len;
        entries.push(EpisodeEntry {
            file,
            seed: ep_seed,
            length: ep.len,
            success: ep.success,
            instruction: ep.instruction.clone(),
        });
        on_episode(i, &ep);
    }
    let first = spec.cameras.first().cloned();
    let meta = DatasetMeta {
        format_version: FORMAT_VERSION,
        env: spec.name.clone(),
        width: first.as_ref().map_or(0, |c| c.width),
        height: first.as_ref().map_or(0, |c| c.height),
        cameras: spec.cameras.clone(),
        state_dim: spec.state_dim,
        action_dim: spec.action_dim,
        fps: spec.control_hz,
        max_steps: spec.max_steps,
        episode_count: n,
        instructions,
        seed,
        noise_std: opts.noise_std,
        perturbations: opts.perturbations,
        env_options: opts.env.clone(),
        episodes: entries,
    };
    if spec
        .cameras
        .iter()
        .any(|c| (c.width, c.height) != (meta.width, meta.height))
    {
        return Err(contract(
            &spec,
            "cameras of different sizes are not supported by format v1".into(),
        ));
    }
    // Written last, through a rename: its presence marks a complete dataset.
    let tmp = out_dir.join(format!("{META_FILE}.tmp"));
    let json = serde_json::to_vec_pretty(&meta).map_err(|source| EpisodeError::Meta {
        path: tmp.clone(),
        source,
    })?;
    std::fs::write(&tmp, json).map_err(io_err(&tmp))?;
    let path = out_dir.join(META_FILE);
    std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
    let successes = meta.episodes.iter().filter(|e| e.success).count();
    Ok(RecordSummary {
        out_dir: out_dir.to_path_buf(),
        episodes: n,
        successes,
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::{read_episode, read_meta, ACTION_TENSOR, STATE_TENSOR};
    use crate::registry::EnvOptions;
    use crate::shell_game::{ShellGameConfig, ShellGameEnv};
    use std::collections::HashMap;

    fn opts_wrist() -> RecordOptions {
        RecordOptions {
            env: EnvOptions {
                wrist_camera: Some(true),
                ..EnvOptions::default()
            },
            ..RecordOptions::default()
        }
    }

    #[test]
    fn write_then_read_back_is_identical() {
        let dir = tempfile::tempdir().unwrap();
        let summary = record_episodes("shell-game", 3, 40, dir.path(), &opts_wrist()).unwrap();
        assert_eq!(
            (summary.episodes, summary.successes, summary.frames),
            (3, 3, 3 * 36)
        );
        let meta = read_meta(dir.path()).unwrap();
        assert_eq!(meta.episode_count, 3);
        assert_eq!(
            (meta.width, meta.height, meta.state_dim, meta.action_dim),
            (64, 64, 2, 2)
        );
        assert_eq!(meta.instructions, ["touch the place that was marked"]);
        let mut files: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        files.sort();
        assert_eq!(
            files,
            [
                "episode_000000.safetensors",
                "episode_000001.safetensors",
                "episode_000002.safetensors",
                "meta.json"
            ],
            "no temp files left behind"
        );
        let mut env = ShellGameEnv::new(ShellGameConfig {
            camera: crate::scene::SceneCameraConfig {
                wrist: true,
                ..Default::default()
            },
            ..Default::default()
        })
        .unwrap();
        for (i, entry) in meta.episodes.iter().enumerate() {
            assert_eq!(entry.seed, 40 + i as u64);
            let read = read_episode(&dir.path().join(&entry.file)).unwrap();
            let fresh =
                record_episode(&mut env, entry.seed, 0.0, &Perturbations::default()).unwrap();
            assert_eq!(read, fresh);
            assert_eq!(read.cameras.len(), 2);
            assert_eq!(read.cameras[0].data.len(), 36 * 64 * 64 * 3);
        }
    }

    #[test]
    fn clean_actions_lead_the_state_by_one_step() {
        let mut env = make_env("reach", &EnvOptions::default()).unwrap();
        let ep = record_episode(env.as_mut(), 8, 0.0, &Perturbations::default()).unwrap();
        assert!(ep.success);
        for t in 0..ep.len - 1 {
            let next = ep.state_at(t + 1).unwrap();
            assert_eq!(ep.action_at(t).unwrap(), &next[2..4], "t {t}");
        }
        assert_eq!(ep.cameras[0].frame(0).unwrap().dimensions(), (64, 64));
        assert!(ep.cameras[0].frame(ep.len).is_none());
    }

    #[test]
    fn noise_perturbs_the_states_but_not_the_expert_labels() {
        let mut env = make_env("shell-game", &EnvOptions::default()).unwrap();
        let clean = record_episode(env.as_mut(), 3, 0.0, &Perturbations::default()).unwrap();
        let noisy = record_episode(env.as_mut(), 3, 0.05, &Perturbations::default()).unwrap();
        assert_eq!(
            noisy,
            record_episode(env.as_mut(), 3, 0.05, &Perturbations::default()).unwrap()
        );
        assert_ne!(clean.state, noisy.state);
        // Every recorded action is the expert's clean choice at the state it
        // saw: one bounded step toward its goal, so never farther than the
        // arm's max speed from that state.
        for t in 0..noisy.len {
            let (s, a) = (noisy.state_at(t).unwrap(), noisy.action_at(t).unwrap());
            assert!((s[0] - a[0]).hypot(s[1] - a[1]) <= 0.16 * 1.001, "t {t}");
        }
        assert!(noisy.success, "the expert recovers from small noise");
    }

    #[test]
    fn pushes_throw_the_arm_off_course_and_the_labels_bring_it_back() {
        let mut env = make_env("shell-game", &EnvOptions::default()).unwrap();
        let off = Perturbations::default();
        let push = Perturbations {
            push_prob: 0.1,
            push_std: 0.3,
            push_steps: 2,
            ..Perturbations::default()
        };
        let noisy = record_episode(env.as_mut(), 3, 0.03, &off).unwrap();
        let pushed = record_episode(env.as_mut(), 3, 0.03, &push).unwrap();
        assert_eq!(
            pushed,
            record_episode(env.as_mut(), 3, 0.03, &push).unwrap()
        );
        // Off means off: the noise stream is untouched by the push stream.
        let zero = Perturbations {
            push_prob: 0.0,
            ..push
        };
        assert_eq!(noisy, record_episode(env.as_mut(), 3, 0.03, &zero).unwrap());
        // Somewhere the arm moved far from where its clean action led.
        let jump = (0..pushed.len - 1)
            .map(|t| {
                let (a, next) = (
                    pushed.action_at(t).unwrap(),
                    pushed.state_at(t + 1).unwrap(),
                );
                (a[0] - next[0]).hypot(a[1] - next[1])
            })
            .fold(0.0f32, f32::max);
        assert!(jump > 0.1, "largest departure {jump}");
        for t in 0..pushed.len {
            let (s, a) = (pushed.state_at(t).unwrap(), pushed.action_at(t).unwrap());
            assert!((s[0] - a[0]).hypot(s[1] - a[1]) <= 0.16 * 1.001, "t {t}");
        }
        for bad in [
            Perturbations {
                push_prob: 1.5,
                ..push
            },
            Perturbations {
                push_std: f32::NAN,
                ..push
            },
            Perturbations {
                push_steps: 0,
                ..push
            },
        ] {
            assert!(matches!(
                record_episode(env.as_mut(), 3, 0.0, &bad),
                Err(EpisodeError::InvalidOptions(_))
            ));
        }
    }

    #[test]
    fn holds_stop_the_arm_short_and_the_labels_set_it_off_again() {
        let mut env = make_env("shell-game", &EnvOptions::default()).unwrap();
        let hold = Perturbations {
            hold_prob: 0.2,
            hold_steps: 4,
            ..Perturbations::default()
        };
        let ep = record_episode(env.as_mut(), 5, 0.0, &hold).unwrap();
        assert_eq!(ep, record_episode(env.as_mut(), 5, 0.0, &hold).unwrap());
        // Some step stands still although its clean action moves on.
        let stalled = (0..ep.len - 1).any(|t| {
            let (s, next, a) = (
                ep.state_at(t).unwrap(),
                ep.state_at(t + 1).unwrap(),
                ep.action_at(t).unwrap(),
            );
            (s[0] - next[0]).hypot(s[1] - next[1]) < 1e-6 && (s[0] - a[0]).hypot(s[1] - a[1]) > 0.05
        });
        assert!(stalled, "no hold short of the goal");
        let bad = Perturbations {
            hold_steps: 0,
            ..hold
        };
        assert!(matches!(
            record_episode(env.as_mut(), 5, 0.0, &bad),
            Err(EpisodeError::InvalidOptions(_))
        ));
    }

    #[test]
    fn existing_datasets_are_not_clobbered_unless_asked() {
        let dir = tempfile::tempdir().unwrap();
        let opts = RecordOptions::default();
        record_episodes("reach", 2, 0, dir.path(), &opts).unwrap();
        assert!(matches!(
            record_episodes("reach", 1, 0, dir.path(), &opts),
            Err(EpisodeError::DatasetExists { .. })
        ));
        let over = RecordOptions {
            overwrite: true,
            ..opts
        };
        record_episodes("reach", 1, 5, dir.path(), &over).unwrap();
        assert!(!dir.path().join("episode_000001.safetensors").exists());
        assert_eq!(read_meta(dir.path()).unwrap().episode_count, 1);
    }

    #[test]
    fn bad_options_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let noisy = RecordOptions {
            noise_std: f32::NAN,
            ..RecordOptions::default()
        };
        assert!(matches!(
            record_episodes("reach", 1, 0, dir.path(), &noisy),
            Err(EpisodeError::InvalidOptions(_))
        ));
        assert!(matches!(
            record_episodes("reach", 0, 0, dir.path(), &RecordOptions::default()),
            Err(EpisodeError::InvalidOptions(_))
        ));
        assert!(matches!(
            record_episodes("nope", 1, 0, dir.path(), &RecordOptions::default()),
            Err(EpisodeError::Env(_))
        ));
    }

    /// Writes a safetensors file from raw parts, for malformed-file tests.
    fn write_raw(
        path: &Path,
        tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>,
        meta: &[(&str, &str)],
    ) {
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        let meta: HashMap<String, String> = meta
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        safetensors::serialize_to_file(views, Some(meta), path).unwrap();
    }

    use safetensors::tensor::{Dtype, TensorView};

    const GOOD_META: [(&str, &str); 4] = [
        ("env", "x"),
        ("instruction", "i"),
        ("seed", "1"),
        ("success", "true"),
    ];

    fn good_tensors() -> Vec<(&'static str, Dtype, Vec<usize>, Vec<u8>)> {
        vec![
            (STATE_TENSOR, Dtype::F32, vec![2, 1], vec![0; 8]),
            (ACTION_TENSOR, Dtype::F32, vec![2, 1], vec![0; 8]),
            (
                "observation.images.top",
                Dtype::U8,
                vec![2, 1, 1, 3],
                vec![0; 6],
            ),
        ]
    }

    #[test]
    fn bad_files_are_typed_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.safetensors");
        write_raw(&p, good_tensors(), &GOOD_META);
        assert!(read_episode(&p).is_ok(), "the baseline file is valid");

        assert!(matches!(
            read_episode(&dir.path().join("missing.safetensors")),
            Err(EpisodeError::Io { .. })
        ));
        std::fs::write(&p, b"not a safetensors file").unwrap();
        assert!(matches!(
            read_episode(&p),
            Err(EpisodeError::SafeTensors { .. })
        ));

        let mut t = good_tensors();
        t.remove(1);
        write_raw(&p, t, &GOOD_META);
        assert!(
            matches!(read_episode(&p), Err(EpisodeError::MissingTensor { name, .. }) if name == "action")
        );

        let mut t = good_tensors();
        t[0] = (STATE_TENSOR, Dtype::U8, vec![2, 8], vec![0; 16]);
        write_raw(&p, t, &GOOD_META);
        assert!(matches!(read_episode(&p), Err(EpisodeError::Dtype { .. })));

        let mut t = good_tensors();
        t[1] = (ACTION_TENSOR, Dtype::F32, vec![3, 1], vec![0; 12]);
        write_raw(&p, t, &GOOD_META);
        assert!(matches!(read_episode(&p), Err(EpisodeError::Shape { .. })));

        let mut t = good_tensors();
        t[2] = (
            "observation.images.top",
            Dtype::U8,
            vec![2, 1, 1, 4],
            vec![0; 8],
        );
        write_raw(&p, t, &GOOD_META);
        assert!(matches!(read_episode(&p), Err(EpisodeError::Shape { .. })));

        let mut t = good_tensors();
        t.remove(2);
        write_raw(&p, t, &GOOD_META);
        assert!(matches!(
            read_episode(&p),
            Err(EpisodeError::MissingTensor { .. })
        ));

        write_raw(&p, good_tensors(), &GOOD_META[..3]);
        assert!(
            matches!(read_episode(&p), Err(EpisodeError::Metadata { key, .. }) if key == "success")
        );
        let mut meta = GOOD_META;
        meta[2] = ("seed", "-4");
        write_raw(&p, good_tensors(), &meta);
        assert!(
            matches!(read_episode(&p), Err(EpisodeError::Metadata { key, .. }) if key == "seed")
        );
        let mut meta = GOOD_META.to_vec();
        meta.push(("format_version", "2"));
        write_raw(&p, good_tensors(), &meta);
        assert!(matches!(
            read_episode(&p),
            Err(EpisodeError::Version { .. })
        ));
    }

    #[test]
    fn bad_meta_json_is_a_typed_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            read_meta(dir.path()),
            Err(EpisodeError::Io { .. })
        ));
        std::fs::write(dir.path().join(META_FILE), "{").unwrap();
        assert!(matches!(
            read_meta(dir.path()),
            Err(EpisodeError::Meta { .. })
        ));
        std::fs::write(dir.path().join(META_FILE), r#"{"format_version": 9}"#).unwrap();
        assert!(matches!(
            read_meta(dir.path()),
            Err(EpisodeError::Version { .. })
        ));
        std::fs::write(dir.path().join(META_FILE), r#"{"format_version": 1}"#).unwrap();
        assert!(matches!(
            read_meta(dir.path()),
            Err(EpisodeError::Meta { .. })
        ));
    }
}
