//! `shell-game`: the memory task.
//!
//! Three identical grey places; a cue marks one of them for the first
//! `cue_steps` frames only. The expert makes a cue-independent motion until
//! `decide_step`, then goes to the cued place. From `cue_steps` to
//! `decide_step` nothing observable (frame, state, the expert's own motion)
//! depends on the cue, so a policy can only act correctly at `decide_step`
//! if it remembers a frame older than `decide_step − cue_steps + 1` steps.

use serde::{Deserialize, Serialize};

use super::arm::{PlanarArm, PlanarArmConfig};
use super::env::{check_action, EnvError, EnvSpec, Environment, Frame, GoalGap, StepOutcome};
use super::geom::{Rect, Vec2};
use super::layout::{sample_separated, spread_is_feasible};
use super::rng::SimRng;
use super::scene::{draw_arm, SceneCameraConfig, BACKGROUND};

/// Registry name of this environment.
pub const NAME: &str = "shell-game";
/// The instruction of every episode (the cue, not the text, names the goal).
pub const INSTRUCTION: &str = "touch the place that was marked";
/// Number of places per episode.
pub const PLACES: usize = 3;

/// Luma ≈ 130 / 164 / 249 (links 55, background 28): the cue is the
/// brightest thing in the scene, and the end-effector never looks like a
/// place.
const PLACE_COLOUR: [u8; 3] = [130, 130, 130];
const EE_COLOUR: [u8; 3] = [255, 150, 40];
/// Colour of the cue marker drawn on the cued place.
pub const CUE_COLOUR: [u8; 3] = [255, 255, 170];

/// Random streams of one seed: the cue has its own, so the same seed with
/// another cue keeps the layout (see `layout_for_seed`).
const LAYOUT_STREAM: u64 = 1;
const CUE_STREAM: u64 = 2;

/// Every constant of the task. The timing defaults are fixed by the
/// experiment's design, not tuned to any model: see `docs/environments.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShellGameConfig {
    /// Image size and cameras.
    pub camera: SceneCameraConfig,
    /// The arm's geometry and speed limit.
    pub arm: PlanarArmConfig,
    /// The cue is drawn in frames `[0, cue_steps)`. 4 (default): a short
    /// cue, so frame 4 is the first frame without it. Past `decide_step`
    /// (up to `max_steps`: always visible) no memory is needed.
    pub cue_steps: usize,
    /// The expert's first cue-dependent action. 12 (default): a dense
    /// 8-frame history at step 12 reaches back only to frame 12 − 8 = 4, the
    /// first cue-free frame, while Fibonacci offsets reach frame 0 (offset
    /// 13, clamped to the episode start at step 12) and keep seeing cue
    /// frames at later steps (13 → 0..3 at steps 13..16, 21 → 21..24).
    pub decide_step: usize,
    /// Episode length. 36 (default): the expert arrives by ~step 22 and holds
    /// still, so a late but correct policy still succeeds.
    pub max_steps: usize,
    /// Control rate in Hz (the fps of recorded episodes).
    pub control_hz: f32,
    /// Drawn radius of a place.
    pub place_radius: f32,
    /// Drawn radius of the cue marker, centred on its place.
    pub cue_radius: f32,
    /// Success: the end-effector ends within this of the cued place.
    pub success_radius: f32,
    /// Places are at least this far apart (> 2 · success_radius, so at most
    /// one place can be touched).
    pub min_separation: f32,
    /// Place positions are drawn from this box (must be reachable).
    pub place_region: Rect,
    /// The end-effector starts here (random per episode, cue-independent).
    pub home_region: Rect,
    /// Where the expert waits before `decide_step`: the top of the
    /// workspace, above every place, the same in every episode.
    pub ready_point: Vec2,
    /// Draw the arm's links as well as the end-effector dot.
    pub draw_links: bool,
}

impl Default for ShellGameConfig {
    fn default() -> Self {
        Self {
            camera: SceneCameraConfig::default(),
            arm: PlanarArmConfig::default(),
            cue_steps: 4,
            decide_step: 12,
            max_steps: 36,
            control_hz: 10.0,
            place_radius: 0.13,
            cue_radius: 0.08,
            success_radius: 0.13,
            min_separation: 0.5,
            place_region: Rect::new(-0.75, -0.55, 0.75, 0.45),
            home_region: Rect::new(-0.6, -0.9, 0.6, -0.7),
            ready_point: Vec2::new(0.0, 0.8),
            draw_links: true,
        }
    }
}

impl ShellGameConfig {
    /// Checks that the config makes a solvable task: valid cameras and arm,
    /// `1 <= cue_steps <= max_steps`, `decide_step < max_steps`, positive rate
    /// and radii, reachable regions, three places that fit apart, a start and
    /// wait clear of every place, and enough steps after `decide_step` for the
    /// expert to reach any place.
    pub fn validate(&self) -> Result<(), String> {
        self.camera.validate()?;
        self.arm.validate()?;
        // A cue that outlasts the decision (cue_steps > decide_step) makes
        // the task memoryless: the easy rungs of the training ladder.
        if !(1 <= self.cue_steps
            && self.cue_steps <= self.max_steps
            && self.decide_step < self.max_steps)
        {
            return Err("need 1 <= cue_steps <= max_steps and decide_step < max_steps".into());
        }
        let radii = [
            self.control_hz,
            self.place_radius,
            self.cue_radius,
            self.success_radius,
        ];
        if !radii.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err("control_hz and radii must be finite and > 0".into());
        }
        let ready = Rect {
            min: self.ready_point,
            max: self.ready_point,
        };
        for (what, r) in [
            ("place_region", &self.place_region),
            ("home_region", &self.home_region),
            ("ready_point", &ready),
        ] {
            if !self.arm.covers(r) {
                return Err(format!("{what} must be reachable by the arm"));
            }
        }
        if !spread_is_feasible(&self.place_region, PLACES, self.min_separation) {
            return Err("min_separation does not fit three places in place_region".into());
        }
        if self.min_separation <= 2.0 * self.success_radius {
            return Err("min_separation must exceed 2 * success_radius".into());
        }
        // Neither the start nor the wait may already count as a touch.
        if self.home_region.gap(&self.place_region) <= self.success_radius
            || ready.gap(&self.place_region) <= self.success_radius
        {
            return Err("home_region and ready_point must be clear of the places".into());
        }
        // The expert is somewhere on the segment home → ready at decide_step;
        // the farthest place from any such point is a corner seen from an end.
        let far = self
            .home_region
            .corners()
            .iter()
            .chain([&self.ready_point])
            .map(|p| self.place_region.max_dist_from(*p))
            .fold(0.0, f32::max);
        if far > (self.max_steps - self.decide_step) as f32 * self.arm.max_speed {
            return Err(
                "the expert cannot reach every place between decide_step and max_steps".into(),
            );
        }
        Ok(())
    }
}

/// One episode's hidden and visible set-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShellLayout {
    /// Centres of the three places, in workspace units.
    pub places: [Vec2; PLACES],
    /// The end-effector's start position, in workspace units.
    pub home: Vec2,
    /// Index into `places` of the cued one.
    pub cue: usize,
}

/// The `shell-game` environment (see the module docs). State: `[ee_x, ee_y]`
/// (workspace units); action: an absolute end-effector target `[x, y]`;
/// success is judged at `max_steps` only.
pub struct ShellGameEnv {
    cfg: ShellGameConfig,
    layout: ShellLayout,
    arm: PlanarArm,
    t: usize,
    done: bool,
}

impl ShellGameEnv {
    /// Builds the environment with seed 0's layout ([`EnvError::InvalidConfig`]
    /// if `cfg` fails validation).
    pub fn new(cfg: ShellGameConfig) -> Result<Self, EnvError> {
        cfg.validate().map_err(|reason| EnvError::InvalidConfig {
            env: NAME.into(),
            reason,
        })?;
        let layout = layout_for_seed(&cfg, 0);
        let arm = PlanarArm::at(&cfg.arm, layout.home);
        Ok(Self {
            cfg,
            layout,
            arm,
            t: 0,
            done: false,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &ShellGameConfig {
        &self.cfg
    }

    /// The current episode's layout, cue included (privileged).
    pub fn layout(&self) -> &ShellLayout {
        &self.layout
    }

    /// The index of the next frame `step` returns minus one: 0 after reset.
    pub fn step_index(&self) -> usize {
        self.t
    }

    /// Starts an episode from an explicit layout (e.g. the seed's layout with
    /// another cue, to compare episodes that differ only in the cue).
    pub fn reset_with_layout(&mut self, layout: ShellLayout) -> Result<Frame, EnvError> {
        let finite = layout.home.is_finite() && layout.places.iter().all(|p| p.is_finite());
        if layout.cue >= PLACES || !finite {
            return Err(EnvError::InvalidConfig {
                env: NAME.into(),
                reason: format!("layout needs cue < {PLACES} and finite positions"),
            });
        }
        self.arm = PlanarArm::at(&self.cfg.arm, layout.home);
        self.layout = layout;
        self.t = 0;
        self.done = false;
        Ok(self.frame())
    }

    fn cue_visible(&self) -> bool {
        self.t < self.cfg.cue_steps
    }

    fn frame(&self) -> Frame {
        let cfg = &self.cfg;
        let images = cfg.camera.render(self.arm.ee, |c| {
            c.clear(BACKGROUND);
            for p in &self.layout.places {
                c.disc(*p, cfg.place_radius, PLACE_COLOUR);
            }
            draw_arm(c, &cfg.arm, &self.arm, cfg.draw_links, EE_COLOUR);
            // Last, so the arm can never hide the cue while it is shown.
            if self.cue_visible() {
                c.disc(
                    self.layout.places[self.layout.cue],
                    cfg.cue_radius,
                    CUE_COLOUR,
                );
            }
        });
        Frame {
            images,
            state: vec![self.arm.ee.x, self.arm.ee.y],
        }
    }
}

/// The layout `reset(seed)` uses. Places and home come from one random
/// stream and the cue from another, independent of positions and order, so
/// the layout itself carries no information about the cue.
pub fn layout_for_seed(cfg: &ShellGameConfig, seed: u64) -> ShellLayout {
    let mut rng = SimRng::derive(seed, LAYOUT_STREAM);
    let places = sample_separated(&cfg.place_region, cfg.min_separation, &mut rng);
    let home = cfg.home_region.sample(&mut rng);
    let cue = SimRng::derive(seed, CUE_STREAM).below(PLACES);
    ShellLayout { places, home, cue }
}

impl Environment for ShellGameEnv {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            name: NAME.into(),
            instruction: INSTRUCTION.into(),
            cameras: self.cfg.camera.specs(),
            state_dim: 2,
            action_dim: 2,
            max_steps: self.cfg.max_steps,
            control_hz: self.cfg.control_hz,
        }
    }

    fn reset(&mut self, seed: u64) -> Frame {
        let layout = layout_for_seed(&self.cfg, seed);
        // The seed's own layout is always valid (cue < PLACES, finite).
        self.arm = PlanarArm::at(&self.cfg.arm, layout.home);
        self.layout = layout;
        self.t = 0;
        self.done = false;
        self.frame()
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, EnvError> {
        if self.done {
            return Err(EnvError::EpisodeOver { steps: self.t });
        }
        check_action(action, 2)?;
        self.arm
            .step_toward(&self.cfg.arm, Vec2::new(action[0], action[1]));
        self.t += 1;
        self.done = self.t >= self.cfg.max_steps;
        // Judged only at the end: passing over a place on the way is fine.
        let success = self.done
            && self.arm.ee.dist(self.layout.places[self.layout.cue]) <= self.cfg.success_radius;
        Ok(StepOutcome {
            frame: self.frame(),
            reward: if success { 1.0 } else { 0.0 },
            done: self.done,
            success,
        })
    }

    fn hold_action(&self) -> Vec<f32> {
        // Actions are end-effector targets: the current position holds.
        vec![self.arm.ee.x, self.arm.ee.y]
    }

    fn expert_action(&self) -> Vec<f32> {
        let goal = if self.t < self.cfg.decide_step {
            self.cfg.ready_point
        } else {
            self.layout.places[self.layout.cue]
        };
        let p = self.cfg.arm.step_point(self.arm.ee, goal);
        vec![p.x, p.y]
    }

    fn goal_gap(&self) -> Option<GoalGap> {
        GoalGap::among(self.arm.ee, &self.layout.places, self.layout.cue)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{palette_check::min_luma_gap, LINK};

    /// Frames 0..max_steps (the last observation included), the states and
    /// the expert's actions of one expert episode, and its success.
    struct Rollout {
        frames: Vec<Frame>,
        actions: Vec<Vec<f32>>,
        success: bool,
    }

    fn rollout(env: &mut ShellGameEnv, layout: ShellLayout) -> Rollout {
        let mut frames = vec![env.reset_with_layout(layout).unwrap()];
        let mut actions = Vec::new();
        loop {
            let a = env.expert_action();
            let out = env.step(&a).unwrap();
            actions.push(a);
            frames.push(out.frame);
            if out.done {
                return Rollout {
                    frames,
                    actions,
                    success: out.success,
                };
            }
        }
    }

    fn with_cue(layout: &ShellLayout, cue: usize) -> ShellLayout {
        ShellLayout {
            cue,
            ..layout.clone()
        }
    }

    fn has_colour(f: &Frame, colour: [u8; 3]) -> bool {
        f.images
            .iter()
            .any(|(_, img)| img.pixels().any(|p| p.0 == colour))
    }

    #[test]
    fn nothing_observable_depends_on_the_cue_between_cue_end_and_decision() {
        let cfg = ShellGameConfig {
            camera: SceneCameraConfig {
                wrist: true,
                ..SceneCameraConfig::default()
            },
            ..ShellGameConfig::default()
        };
        let (cue_steps, decide) = (cfg.cue_steps, cfg.decide_step);
        let mut env = ShellGameEnv::new(cfg.clone()).unwrap();
        for seed in 0..40 {
            let base = layout_for_seed(&cfg, seed);
            let runs: Vec<Rollout> = (0..PLACES)
                .map(|cue| rollout(&mut env, with_cue(&base, cue)))
                .collect();
            for (a, b) in [(0, 1), (0, 2), (1, 2)] {
                let (ra, rb) = (&runs[a], &runs[b]);
                for t in cue_steps..=decide {
                    assert_eq!(ra.frames[t], rb.frames[t], "seed {seed}, frame {t}");
                }
                for t in 0..=decide {
                    assert_eq!(
                        ra.frames[t].state, rb.frames[t].state,
                        "seed {seed}, state {t}"
                    );
                }
                assert_eq!(ra.actions[..decide], rb.actions[..decide], "seed {seed}");
                // The comparison is sensitive: the cue frames and the first
                // decided action do differ.
                for t in 0..cue_steps {
                    assert_ne!(
                        ra.frames[t].images, rb.frames[t].images,
                        "seed {seed}, frame {t}"
                    );
                }
                assert_ne!(ra.actions[decide], rb.actions[decide], "seed {seed}");
            }
        }
    }

    #[test]
    fn the_cue_is_drawn_exactly_in_the_cue_frames() {
        let mut env = ShellGameEnv::new(ShellGameConfig::default()).unwrap();
        for seed in 0..20 {
            let layout = layout_for_seed(env.config(), seed);
            let run = rollout(&mut env, layout);
            for (t, f) in run.frames.iter().enumerate() {
                assert_eq!(has_colour(f, CUE_COLOUR), t < 4, "seed {seed}, frame {t}");
            }
        }
    }

    #[test]
    fn expert_succeeds_on_every_seed_and_arrives_in_time() {
        let mut env = ShellGameEnv::new(ShellGameConfig::default()).unwrap();
        let mut cues = [0usize; PLACES];
        for seed in 0..200 {
            let layout = layout_for_seed(env.config(), seed);
            cues[layout.cue] += 1;
            let target = layout.places[layout.cue];
            let run = rollout(&mut env, layout);
            assert!(run.success, "seed {seed}");
            assert_eq!(run.frames.len(), 37);
            // Waiting at the ready point when the decision comes.
            assert_eq!(run.frames[12].state, vec![0.0, 0.8], "seed {seed}");
            let arrival = run
                .frames
                .iter()
                .position(|f| f.state == vec![target.x, target.y])
                .expect("arrives");
            assert!(arrival <= 24, "seed {seed}: arrives at {arrival}");
        }
        // The cue is not stuck on one place.
        assert!(cues.iter().all(|&n| n > 40), "{cues:?}");
    }

    #[test]
    fn touching_another_place_or_waiting_fails() {
        let mut env = ShellGameEnv::new(ShellGameConfig::default()).unwrap();
        for seed in 0..20 {
            let layout = layout_for_seed(env.config(), seed);
            let wrong = layout.places[(layout.cue + 1) % PLACES];
            env.reset_with_layout(layout).unwrap();
            let mut last = None;
            for _ in 0..36 {
                last = Some(env.step(&[wrong.x, wrong.y]).unwrap());
            }
            let last = last.unwrap();
            assert!(last.done && !last.success && last.reward == 0.0);
        }
        env.reset(3);
        for t in 0..36 {
            let out = env.step(&[0.0, 0.8]).unwrap();
            assert_eq!(out.done, t == 35);
            assert!(!out.success);
        }
        assert!(matches!(
            env.step(&[0.0, 0.0]),
            Err(EnvError::EpisodeOver { steps: 36 })
        ));
    }

    #[test]
    fn reset_is_deterministic_and_layouts_are_valid() {
        let cfg = ShellGameConfig::default();
        let mut env = ShellGameEnv::new(cfg.clone()).unwrap();
        assert_eq!(env.reset(9), env.reset(9));
        assert_ne!(env.reset(9), env.reset(10));
        for seed in 0..200 {
            let l = layout_for_seed(&cfg, seed);
            assert!(cfg.home_region.contains(l.home));
            for (i, p) in l.places.iter().enumerate() {
                assert!(cfg.place_region.contains(*p));
                for q in &l.places[i + 1..] {
                    assert!(p.dist(*q) >= cfg.min_separation);
                }
            }
        }
    }

    #[test]
    fn bad_input_is_typed_errors() {
        let mut env = ShellGameEnv::new(ShellGameConfig::default()).unwrap();
        assert!(matches!(
            env.step(&[0.0, 0.0, 0.0]),
            Err(EnvError::ActionLength { .. })
        ));
        assert!(matches!(
            env.step(&[f32::NAN, 0.0]),
            Err(EnvError::NonFiniteAction { index: 0, .. })
        ));
        let mut l = layout_for_seed(env.config(), 0);
        l.cue = 3;
        assert!(env.reset_with_layout(l).is_err());
        // The ladder's memoryless rungs: a cue visible up to the end.
        for cue_steps in [13, 36] {
            let cfg = ShellGameConfig {
                cue_steps,
                ..Default::default()
            };
            assert!(ShellGameEnv::new(cfg).is_ok(), "cue_steps {cue_steps}");
        }
        for bad in [
            ShellGameConfig {
                cue_steps: 37,
                ..Default::default()
            },
            ShellGameConfig {
                max_steps: 12,
                ..Default::default()
            },
            ShellGameConfig {
                cue_steps: 0,
                ..Default::default()
            },
            ShellGameConfig {
                max_steps: 20,
                ..Default::default()
            },
            ShellGameConfig {
                min_separation: 0.2,
                ..Default::default()
            },
            ShellGameConfig {
                ready_point: Vec2::new(0.0, 0.4),
                ..Default::default()
            },
        ] {
            assert!(matches!(
                ShellGameEnv::new(bad),
                Err(EnvError::InvalidConfig { .. })
            ));
        }
    }

    #[test]
    fn palette_is_distinct_in_luma() {
        let colours = [BACKGROUND, LINK, PLACE_COLOUR, EE_COLOUR, CUE_COLOUR];
        assert!(min_luma_gap(&colours) >= 25, "{}", min_luma_gap(&colours));
    }
}
