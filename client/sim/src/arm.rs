//! The shared 2-link planar arm: kinematics and rate-limited Cartesian motion.
//!
//! An action is an absolute end-effector target. Each step the end-effector
//! moves in a straight line toward the (clipped) target by at most
//! `max_speed`, and the joints follow by analytic IK with a fixed elbow side.
//! The base sits below the visible workspace and the links are equal, so
//! the reachable set inside the workspace box is convex: straight-line
//! motion between reachable points never leaves it.

use serde::{Deserialize, Serialize};

use super::geom::{Rect, Vec2};

/// Geometry and speed limit of the 2-link planar arm (workspace units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanarArmConfig {
    /// Shoulder position, below the workspace so a folded arm stays clear
    /// of the objects the camera must see.
    pub base: Vec2,
    /// Length of the upper link (shoulder to elbow), in workspace units.
    pub link1: f32,
    /// Length of the forearm (elbow to end-effector), in workspace units.
    pub link2: f32,
    /// Most end-effector travel per control step (workspace units).
    pub max_speed: f32,
    /// Targets are clipped into this box (and into the arm's reach).
    pub workspace: Rect,
}

impl Default for PlanarArmConfig {
    fn default() -> Self {
        Self {
            base: Vec2::new(0.0, -1.6),
            link1: 1.35,
            link2: 1.35,
            // 0.16/step crosses the 2-unit workspace in ~13 steps: fast enough
            // for the shell-game expert to reach the ready point by step 12
            // and any place ~10 steps later.
            max_speed: 0.16,
            workspace: Rect::new(-1.0, -1.0, 1.0, 1.0),
        }
    }
}

/// Reach is shrunk a little so IK never sits exactly at the singularity.
const REACH_MARGIN: f32 = 0.999;

impl PlanarArmConfig {
    /// Checks that the links and `max_speed` are finite and positive, the base
    /// finite and the workspace a valid rectangle.
    pub fn validate(&self) -> Result<(), String> {
        let finite = [self.link1, self.link2, self.max_speed]
            .iter()
            .all(|v| v.is_finite())
            && self.base.is_finite();
        if !finite || self.link1 <= 0.0 || self.link2 <= 0.0 || self.max_speed <= 0.0 {
            return Err("arm links and max_speed must be finite and > 0".into());
        }
        if !self.workspace.is_valid() {
            return Err("arm workspace must be a valid rectangle".into());
        }
        Ok(())
    }

    fn max_reach(&self) -> f32 {
        (self.link1 + self.link2) * REACH_MARGIN
    }

    fn min_reach(&self) -> f32 {
        (self.link1 - self.link2).abs() + 1e-3
    }

    /// Whether `p` is reachable and inside the workspace (no clipping needed).
    pub fn reachable(&self, p: Vec2) -> bool {
        let r = p.dist(self.base);
        self.workspace.contains(p) && r <= self.max_reach() && r >= self.min_reach()
    }

    /// Whether every point of `rect` is reachable without clipping.
    pub fn covers(&self, rect: &Rect) -> bool {
        rect.is_valid()
            && self.workspace.contains_rect(rect)
            && rect.max_dist_from(self.base) <= self.max_reach()
            && rect.clamp(self.base).dist(self.base) >= self.min_reach()
    }

    /// The nearest-ish reachable workspace point: box clamp, then radial
    /// projection onto the reach annulus, then box clamp again.
    pub fn clip(&self, p: Vec2) -> Vec2 {
        let p = self.workspace.clamp(p);
        let d = p - self.base;
        let r = d.length();
        let p = if r > self.max_reach() {
            self.base + d * (self.max_reach() / r)
        } else if r < self.min_reach() {
            // r may be 0: pick a direction rather than divide by zero.
            let dir = if r > 0.0 {
                d * (1.0 / r)
            } else {
                Vec2::new(0.0, 1.0)
            };
            self.base + dir * self.min_reach()
        } else {
            p
        };
        self.workspace.clamp(p)
    }

    /// Joint angles `[shoulder, elbow]` (radians) placing the end-effector at
    /// `p` (assumed reachable); the elbow always bends the same way so the
    /// joints are a continuous function of the end-effector position.
    pub fn ik(&self, p: Vec2) -> [f32; 2] {
        let d = p - self.base;
        let (l1, l2) = (self.link1, self.link2);
        let c2 = ((d.x * d.x + d.y * d.y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
        let q2 = c2.acos();
        let q1 = d.y.atan2(d.x) - (l2 * q2.sin()).atan2(l1 + l2 * c2);
        [q1, q2]
    }

    /// Elbow and end-effector positions for joint angles `q`.
    pub fn fk(&self, q: [f32; 2]) -> (Vec2, Vec2) {
        let elbow = self.base + Vec2::new(q[0].cos(), q[0].sin()) * self.link1;
        let ee = elbow + Vec2::new((q[0] + q[1]).cos(), (q[0] + q[1]).sin()) * self.link2;
        (elbow, ee)
    }

    /// One bounded step from `from` toward `target`, as the expert plans it
    /// and the env executes it (shared so they agree bit for bit).
    pub fn step_point(&self, from: Vec2, target: Vec2) -> Vec2 {
        let target = self.clip(target);
        let d = target - from;
        let len = d.length();
        // The tolerance lets a target planned exactly `max_speed` away (an
        // expert waypoint) be reached exactly despite rounding.
        if len <= self.max_speed * (1.0 + 1e-4) {
            target
        } else {
            self.clip(from + d * (self.max_speed / len))
        }
    }
}

/// The arm's state: end-effector position (authoritative) and joints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarArm {
    /// End-effector position, in workspace units; always reachable.
    pub ee: Vec2,
    /// Joint angles `[shoulder, elbow]` in radians, the IK of `ee`.
    pub joints: [f32; 2],
}

impl PlanarArm {
    /// The arm with its end-effector at `p`, clipped into reach and workspace.
    pub fn at(cfg: &PlanarArmConfig, p: Vec2) -> Self {
        let ee = cfg.clip(p);
        Self {
            ee,
            joints: cfg.ik(ee),
        }
    }

    /// Moves one control step toward `target`: at most `max_speed` along a
    /// straight line (see [`PlanarArmConfig::step_point`]).
    pub fn step_toward(&mut self, cfg: &PlanarArmConfig, target: Vec2) {
        *self = Self::at(cfg, cfg.step_point(self.ee, target));
    }

    /// The elbow's position, by forward kinematics of the joints.
    pub fn elbow(&self, cfg: &PlanarArmConfig) -> Vec2 {
        cfg.fk(self.joints).0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_then_fk_round_trips_over_the_workspace() {
        let cfg = PlanarArmConfig::default();
        for i in 0..=20 {
            for j in 0..=20 {
                let p = cfg.clip(Vec2::new(-1.0 + 0.1 * i as f32, -1.0 + 0.1 * j as f32));
                assert!(cfg.reachable(p), "{p:?}");
                let (_, ee) = cfg.fk(cfg.ik(p));
                assert!(ee.dist(p) < 1e-4, "{p:?} -> {ee:?}");
            }
        }
    }

    #[test]
    fn unreachable_targets_are_clipped() {
        let cfg = PlanarArmConfig::default();
        for p in [
            Vec2::new(5.0, 5.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(0.0, -9.0),
        ] {
            let c = cfg.clip(p);
            assert!(cfg.reachable(c), "{p:?} -> {c:?}");
        }
        // The top corner is outside the reach disc, so it moves.
        assert_ne!(cfg.clip(Vec2::new(1.0, 1.0)), Vec2::new(1.0, 1.0));
    }

    #[test]
    fn motion_is_rate_limited_and_arrives() {
        let cfg = PlanarArmConfig::default();
        let mut arm = PlanarArm::at(&cfg, Vec2::new(0.0, -0.8));
        let goal = Vec2::new(0.5, 0.5);
        let mut steps = 0;
        while arm.ee != goal {
            let before = arm.ee;
            arm.step_toward(&cfg, goal);
            assert!(before.dist(arm.ee) <= cfg.max_speed * 1.001);
            steps += 1;
            assert!(steps < 100, "never arrived");
        }
        let expected = (Vec2::new(0.0, -0.8).dist(goal) / cfg.max_speed).ceil() as usize;
        assert_eq!(steps, expected);
    }
}
