//! `configs/piper.toml` / `configs/piper-dual.toml`: buses, speeds, safety limits.
//!
//! Only the aggregate: each section's type, defaults and own checks live with
//! the module it configures, so this module points down and nothing below
//! needs it.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::arm::ArmConfig;
use super::bridge::config::BridgeConfig;
use super::bus::BusConfig;
use super::camera::CameraConfig;
use super::limits::ARM_DOF;
use super::safety::{SafetyConfig, WatchdogConfig};
use super::twin::TwinConfig;

/// Why a Piper config could not be loaded.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading {path}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The text is not TOML of this schema (unknown keys are refused).
    #[error("parsing {path}")]
    Parse {
        /// The file, or where the text came from.
        path: String,
        /// The parser's error.
        #[source]
        source: toml::de::Error,
    },
    /// It parses but fails a check (limits, rates, duplicate names, …).
    #[error("invalid Piper config: {0}")]
    Invalid(String),
}

/// The whole Piper config file: the arms and every section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiperConfig {
    /// Rate at which the bridge sends commands (the SDK demos use 200 Hz).
    #[serde(default = "default_control_hz")]
    pub control_hz: f64,
    /// One entry per arm; the state vector is 7 values per arm, in this order.
    #[serde(rename = "arm")]
    pub arms: Vec<ArmConfig>,
    /// `[safety]`: limits and per-command steps, shared by all arms.
    #[serde(default)]
    pub safety: SafetyConfig,
    /// `[watchdog]`: what silence from the policy leads to.
    #[serde(default)]
    pub watchdog: WatchdogConfig,
    /// `[sim]`: the simulated arm used for `sim` buses.
    #[serde(default)]
    pub sim: TwinConfig,
    /// The policy bridge: observation rate, session, timeouts.
    #[serde(default)]
    pub bridge: BridgeConfig,
    /// Cameras the bridge sends, in this order (names as the policy knows them).
    #[serde(default, rename = "camera")]
    pub cameras: Vec<CameraConfig>,
}

fn default_control_hz() -> f64 {
    200.0
}

impl PiperConfig {
    /// One simulated arm with default limits (tests, `fibvla-piper sim`).
    pub fn single_sim() -> Self {
        Self {
            control_hz: default_control_hz(),
            arms: vec![ArmConfig::new("sim", BusConfig::Sim)],
            safety: SafetyConfig::default(),
            watchdog: WatchdogConfig::default(),
            sim: TwinConfig::default(),
            bridge: BridgeConfig::default(),
            cameras: vec![CameraConfig::test_pattern("cam_high", 224, 224)],
        }
    }

    /// Reads, parses and validates the TOML file at `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Parses and validates TOML `text`; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|source| ConfigError::Parse {
            path: origin.to_string(),
            source,
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Length of the state and action vectors (7 per arm).
    pub fn state_dim(&self) -> usize {
        ARM_DOF * self.arms.len()
    }

    /// Every section's own checks, plus: at least one arm, 0 < `control_hz` ≤ 1000,
    /// unique arm and camera names.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.arms.is_empty() {
            return bad("at least one [[arm]] is required".into());
        }
        if !(self.control_hz.is_finite() && self.control_hz > 0.0 && self.control_hz <= 1000.0) {
            return bad(format!(
                "control_hz = {} must be in (0, 1000]",
                self.control_hz
            ));
        }
        let mut names = HashSet::new();
        for a in &self.arms {
            if !names.insert(a.name.as_str()) {
                return bad(format!("two arms are named {:?}", a.name));
            }
            a.validate().map_err(ConfigError::Invalid)?;
        }
        self.safety.validate().map_err(ConfigError::Invalid)?;
        self.watchdog.validate().map_err(ConfigError::Invalid)?;
        self.sim.validate().map_err(ConfigError::Invalid)?;
        self.bridge
            .validate(self.control_hz)
            .map_err(ConfigError::Invalid)?;
        let mut cams = HashSet::new();
        for c in &self.cameras {
            c.validate().map_err(ConfigError::Invalid)?;
            if !cams.insert(c.name.as_str()) {
                return bad(format!("two cameras are named {:?}", c.name));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs");

    #[test]
    fn shipped_configs_load() {
        let one = PiperConfig::load(&Path::new(ROOT).join("piper.toml")).unwrap();
        assert_eq!(one.state_dim(), 7);
        let two = PiperConfig::load(&Path::new(ROOT).join("piper-dual.toml")).unwrap();
        assert_eq!(two.state_dim(), 14);
        assert_ne!(two.arms[0].bus, two.arms[1].bus, "two arms need two buses");
        let names = |c: &PiperConfig| c.cameras.iter().map(|c| c.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&one), ["cam_high", "cam_wrist"]);
        assert_eq!(
            names(&two),
            ["cam_high", "cam_left_wrist", "cam_right_wrist"]
        );
        assert_eq!(one.bridge.observation_hz, 30.0);
    }

    #[test]
    fn invalid_configs_are_refused() {
        let base = r#"
            [[arm]]
            name = "a"
            bus = { kind = "socketcan", interface = "can0" }
        "#;
        assert!(PiperConfig::from_toml(base, "t").is_ok());
        for bad in [
            "control_hz = 0.0\n",
            "[watchdog]\nhold_after_ms = 500\ndisable_after_ms = 100\n",
            "[safety]\nmax_joint_step_deg = 0.0\n",
            "[safety]\njoint_max_deg = [200.0, 180.0, 0.0, 100.0, 70.0, 120.0]\n",
            "[bridge]\nobservation_hz = 500.0\n",
            "[bridge]\nmax_steps = 0\n",
            "unknown_key = 1\n",
        ] {
            let text = format!("{bad}{base}");
            assert!(
                PiperConfig::from_toml(&text, "t").is_err(),
                "accepted:\n{text}"
            );
        }
        assert!(PiperConfig::from_toml("", "t").is_err(), "no arm");
        let cam = "\n[[camera]]\nname = \"c\"\n";
        assert!(PiperConfig::from_toml(&format!("{base}{cam}"), "t").is_ok());
        assert!(
            PiperConfig::from_toml(&format!("{base}{cam}{cam}"), "t").is_err(),
            "duplicate camera names"
        );
        let dup = format!("{base}{base}");
        assert!(
            PiperConfig::from_toml(&dup, "t").is_err(),
            "duplicate names"
        );
        let slcan = r#"
            [[arm]]
            name = "a"
            bus = { kind = "slcan", device = "/dev/ttyACM0" }
        "#;
        let cfg = PiperConfig::from_toml(slcan, "t").unwrap();
        assert_eq!(
            cfg.arms[0].bus,
            BusConfig::Slcan {
                device: "/dev/ttyACM0".into(),
                bitrate: 1_000_000,
                serial_baud: 115_200
            }
        );
    }
}
