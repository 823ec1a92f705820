//! `reach`: move the end-effector onto the target of the named colour.
//!
//! A language-grounding task with no memory requirement: the instruction and
//! the current frame together determine the answer.

use serde::{Deserialize, Serialize};

use super::arm::{PlanarArm, PlanarArmConfig};
use super::env::{check_action, EnvError, EnvSpec, Environment, Frame, GoalGap, StepOutcome};
use super::geom::{Rect, Vec2};
use super::layout::{sample_separated, spread_is_feasible};
use super::rng::SimRng;
use super::scene::{draw_arm, SceneCameraConfig, BACKGROUND};

/// Registry name of this environment.
pub const NAME: &str = "reach";

/// The three targets, in a fixed order; positions are shuffled per episode.
/// Luma ≈ 139 / 205 / 103: distinct from each other, the links (55), the
/// background (28) and the end-effector (250).
pub const TARGETS: [(&str, [u8; 3]); 3] = [
    ("red", [255, 110, 90]),
    ("green", [80, 255, 80]),
    ("blue", [60, 100, 255]),
];
const EE_COLOUR: [u8; 3] = [250, 250, 250];

/// Random streams of one seed (see `SimRng::derive`).
const LAYOUT_STREAM: u64 = 1;
const GOAL_STREAM: u64 = 2;

/// Configuration of [`ReachEnv`]; distances in workspace units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReachConfig {
    /// Image size and cameras.
    pub camera: SceneCameraConfig,
    /// The arm's geometry and speed limit.
    pub arm: PlanarArmConfig,
    /// Episode limit, in control steps.
    pub max_steps: usize,
    /// Control rate in Hz (the fps of recorded episodes).
    pub control_hz: f32,
    /// Drawn radius of a target.
    pub target_radius: f32,
    /// Success when the end-effector is this close to the named target.
    pub success_radius: f32,
    /// Targets are at least this far apart, so exactly one can be "reached".
    pub min_separation: f32,
    /// Target positions are drawn from this box (must be reachable).
    pub target_region: Rect,
    /// The end-effector starts here, clear of every target.
    pub home_region: Rect,
    /// Draw the arm's links as well as the end-effector dot.
    pub draw_links: bool,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self {
            camera: SceneCameraConfig::default(),
            arm: PlanarArmConfig::default(),
            // The farthest target is ~13 steps away at max speed: 60 leaves
            // room for a learnt policy's detours.
            max_steps: 60,
            control_hz: 10.0,
            target_radius: 0.1,
            success_radius: 0.1,
            min_separation: 0.45,
            target_region: Rect::new(-0.8, -0.45, 0.8, 0.8),
            home_region: Rect::new(-0.7, -0.95, 0.7, -0.7),
            draw_links: true,
        }
    }
}

impl ReachConfig {
    /// Checks that the config makes a solvable task: valid cameras and arm,
    /// positive rates and radii, reachable regions, three targets that fit apart,
    /// a home clear of every target, and enough steps for the expert.
    pub fn validate(&self) -> Result<(), String> {
        self.camera.validate()?;
        self.arm.validate()?;
        let positive = [self.control_hz, self.target_radius, self.success_radius]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0);
        if !positive || self.max_steps == 0 {
            return Err("max_steps, control_hz and radii must be > 0".into());
        }
        if !self.arm.covers(&self.target_region) || !self.arm.covers(&self.home_region) {
            return Err("target_region and home_region must be reachable".into());
        }
        if !spread_is_feasible(&self.target_region, TARGETS.len(), self.min_separation) {
            return Err("min_separation does not fit three targets in target_region".into());
        }
        if self.min_separation <= 2.0 * self.success_radius {
            return Err("min_separation must exceed 2 * success_radius".into());
        }
        if self.home_region.gap(&self.target_region) <= self.success_radius {
            return Err("home_region must be farther than success_radius from targets".into());
        }
        let far = self
            .home_region
            .corners()
            .iter()
            .map(|c| self.target_region.max_dist_from(*c))
            .fold(0.0, f32::max);
        if far > self.max_steps as f32 * self.arm.max_speed {
            return Err("max_steps too short for the expert to reach every target".into());
        }
        Ok(())
    }
}

/// The `reach` environment: three coloured targets, the instruction names
/// one; the episode succeeds (and ends) as soon as the end-effector is
/// within `success_radius` of it.
/// State: `[joint1, joint2, ee_x, ee_y]` (radians, then workspace units);
/// action: an absolute end-effector target `[x, y]`.
pub struct ReachEnv {
    cfg: ReachConfig,
    targets: [Vec2; 3],
    goal: usize,
    arm: PlanarArm,
    t: usize,
    done: bool,
}

impl ReachEnv {
    /// Builds the environment, reset with seed 0 ([`EnvError::InvalidConfig`] if
    /// `cfg` fails validation).
    pub fn new(cfg: ReachConfig) -> Result<Self, EnvError> {
        cfg.validate().map_err(|reason| EnvError::InvalidConfig {
            env: NAME.into(),
            reason,
        })?;
        let arm = PlanarArm::at(&cfg.arm, Vec2::default());
        let mut env = Self {
            cfg,
            targets: [Vec2::default(); 3],
            goal: 0,
            arm,
            t: 0,
            done: false,
        };
        env.reset(0);
        Ok(env)
    }

    /// Target positions in `TARGETS` order, and the named one's index.
    pub fn targets(&self) -> ([Vec2; 3], usize) {
        (self.targets, self.goal)
    }

    fn instruction(&self) -> String {
        format!("reach the {} target", TARGETS[self.goal].0)
    }

    fn frame(&self) -> Frame {
        let cfg = &self.cfg;
        let images = cfg.camera.render(self.arm.ee, |c| {
            c.clear(BACKGROUND);
            for (p, (_, colour)) in self.targets.iter().zip(TARGETS) {
                c.disc(*p, cfg.target_radius, colour);
            }
            draw_arm(c, &cfg.arm, &self.arm, cfg.draw_links, EE_COLOUR);
        });
        let [q1, q2] = self.arm.joints;
        Frame {
            images,
            state: vec![q1, q2, self.arm.ee.x, self.arm.ee.y],
        }
    }
}

impl Environment for ReachEnv {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            name: NAME.into(),
            instruction: self.instruction(),
            cameras: self.cfg.camera.specs(),
            state_dim: 4,
            action_dim: 2,
            max_steps: self.cfg.max_steps,
            control_hz: self.cfg.control_hz,
        }
    }

    fn reset(&mut self, seed: u64) -> Frame {
        let mut rng = SimRng::derive(seed, LAYOUT_STREAM);
        self.targets = sample_separated(&self.cfg.target_region, self.cfg.min_separation, &mut rng);
        let home = self.cfg.home_region.sample(&mut rng);
        self.goal = SimRng::derive(seed, GOAL_STREAM).below(TARGETS.len());
        self.arm = PlanarArm::at(&self.cfg.arm, home);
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
        let success = self.arm.ee.dist(self.targets[self.goal]) <= self.cfg.success_radius;
        self.done = success || self.t >= self.cfg.max_steps;
        Ok(StepOutcome {
            frame: self.frame(),
            reward: if success { 1.0 } else { 0.0 },
            done: self.done,
            success,
        })
    }

    fn goal_gap(&self) -> Option<GoalGap> {
        GoalGap::among(self.arm.ee, &self.targets, self.goal)
    }

    fn hold_action(&self) -> Vec<f32> {
        // Actions are end-effector targets: the current position holds.
        vec![self.arm.ee.x, self.arm.ee.y]
    }

    fn expert_action(&self) -> Vec<f32> {
        // One max-speed step straight at the named target.
        let p = self
            .cfg
            .arm
            .step_point(self.arm.ee, self.targets[self.goal]);
        vec![p.x, p.y]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{palette_check::min_luma_gap, LINK};

    fn run_expert(env: &mut ReachEnv, seed: u64) -> (bool, usize) {
        env.reset(seed);
        for t in 1..=env.cfg.max_steps {
            let out = env.step(&env.expert_action()).expect("valid action");
            if out.done {
                return (out.success, t);
            }
        }
        (false, env.cfg.max_steps)
    }

    #[test]
    fn expert_always_succeeds_quickly() {
        let mut env = ReachEnv::new(ReachConfig::default()).unwrap();
        for seed in 0..200 {
            let (ok, steps) = run_expert(&mut env, seed);
            assert!(ok, "seed {seed}");
            assert!(steps <= 16, "seed {seed}: {steps} steps");
        }
    }

    #[test]
    fn instruction_names_the_goal_colour_and_varies() {
        let mut env = ReachEnv::new(ReachConfig::default()).unwrap();
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..30 {
            env.reset(seed);
            let (_, goal) = env.targets();
            let instr = env.spec().instruction;
            assert_eq!(instr, format!("reach the {} target", TARGETS[goal].0));
            seen.insert(instr);
        }
        assert_eq!(seen.len(), 3);
    }

    #[test]
    fn a_passive_policy_fails_at_max_steps() {
        let mut env = ReachEnv::new(ReachConfig::default()).unwrap();
        let frame = env.reset(5);
        let stay = [frame.state[2], frame.state[3]];
        let mut last = None;
        for _ in 0..60 {
            last = Some(env.step(&stay).unwrap());
        }
        let last = last.unwrap();
        assert!(last.done && !last.success);
        assert!(matches!(
            env.step(&stay),
            Err(EnvError::EpisodeOver { steps: 60 })
        ));
    }

    #[test]
    fn bad_actions_are_errors_not_panics() {
        let mut env = ReachEnv::new(ReachConfig::default()).unwrap();
        assert_eq!(
            env.step(&[0.0]),
            Err(EnvError::ActionLength {
                expected: 2,
                got: 1
            })
        );
        assert!(matches!(
            env.step(&[0.0, f32::INFINITY]),
            Err(EnvError::NonFiniteAction { index: 1, .. })
        ));
        // A far-away target is clipped, not an error.
        assert!(env.step(&[1e6, -1e6]).is_ok());
    }

    #[test]
    fn state_and_cameras_match_the_spec() {
        let cfg = ReachConfig {
            camera: SceneCameraConfig {
                width: 48,
                height: 32,
                wrist: true,
            },
            ..ReachConfig::default()
        };
        let mut env = ReachEnv::new(cfg).unwrap();
        let spec = env.spec();
        let f = env.reset(1);
        assert_eq!(f.state.len(), spec.state_dim);
        let names: Vec<&str> = f.images.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["top", "wrist"]);
        for ((name, img), cam) in f.images.iter().zip(&spec.cameras) {
            assert_eq!((name, img.width(), img.height()), (&cam.name, 48, 32));
        }
        let (_, ee) = env.cfg.arm.fk([f.state[0], f.state[1]]);
        assert!(ee.dist(Vec2::new(f.state[2], f.state[3])) < 1e-4);
    }

    #[test]
    fn palette_is_distinct_in_luma() {
        let mut colours = vec![BACKGROUND, LINK, EE_COLOUR];
        colours.extend(TARGETS.iter().map(|(_, c)| *c));
        assert!(min_luma_gap(&colours) >= 25, "{}", min_luma_gap(&colours));
    }

    #[test]
    fn invalid_configs_are_rejected() {
        let bad = ReachConfig {
            min_separation: 0.1,
            ..ReachConfig::default()
        };
        assert!(matches!(
            ReachEnv::new(bad),
            Err(EnvError::InvalidConfig { .. })
        ));
        let bad = ReachConfig {
            max_steps: 3,
            ..ReachConfig::default()
        };
        assert!(ReachEnv::new(bad).is_err());
    }
}
