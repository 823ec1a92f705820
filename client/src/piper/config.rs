//! `configs/piper.toml` / `configs/piper-dual.toml`: buses, speeds, safety limits.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::bridge::BridgeConfig;
use super::camera::CameraConfig;
use super::safety::SafetyConfig;
use super::sim::SimConfig;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("reading {path}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("parsing {path}")]
    Parse {
        path: String,
        #[source]
        source: toml::de::Error,
    },
    #[error("invalid Piper config: {0}")]
    Invalid(String),
}

/// The SDK joint limits (rad): J1 ±150°, J2 0…180°, J3 −170…0°, J4 ±100°, J5 ±70°, J6 ±120°.
pub const SDK_JOINT_MIN_DEG: [f64; 6] = [-150.0, 0.0, -170.0, -100.0, -70.0, -120.0];
pub const SDK_JOINT_MAX_DEG: [f64; 6] = [150.0, 180.0, 0.0, 100.0, 70.0, 120.0];
/// Gripper stroke range, m.
pub const SDK_GRIPPER_MAX_M: f64 = 0.07;

/// The state/action layout per arm: six joints (rad) then the gripper (m).
pub const ARM_DOF: usize = 7;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiperConfig {
    /// Rate at which the bridge sends commands (the SDK demos use 200 Hz).
    #[serde(default = "default_control_hz")]
    pub control_hz: f64,
    /// One entry per arm; the state vector is 7 values per arm, in this order.
    #[serde(rename = "arm")]
    pub arms: Vec<ArmConfig>,
    #[serde(default)]
    pub safety: SafetyConfig,
    #[serde(default)]
    pub watchdog: WatchdogConfig,
    #[serde(default)]
    pub sim: SimConfig,
    /// The policy bridge: observation rate, session, timeouts.
    #[serde(default)]
    pub bridge: BridgeConfig,
    /// Cameras the bridge sends, in this order (names as the policy knows them).
    #[serde(default, rename = "camera")]
    pub cameras: Vec<CameraConfig>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    pub name: String,
    pub bus: BusConfig,
    /// 0x151 byte 2, percent of the arm's maximum joint speed.
    #[serde(default = "default_speed")]
    pub speed_percent: u8,
    /// Gripper effort sent with every 0x159, 0.001 N·m (1000 = 1 N·m, as the demos).
    #[serde(default = "default_gripper_effort")]
    pub gripper_effort: u16,
    /// How long `Arm::enable`/`disable` retry before giving up.
    #[serde(default = "default_enable_timeout_ms")]
    pub enable_timeout_ms: u64,
    /// Period of the `EnableArm(7)` / `DisableArm(7)` retries.
    #[serde(default = "default_enable_retry_ms")]
    pub enable_retry_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum BusConfig {
    /// Linux SocketCAN interface, already up at 1 Mbit/s.
    Socketcan { interface: String },
    /// A serial (slcan) USB-CAN adapter.
    Slcan {
        device: String,
        #[serde(default = "default_bitrate")]
        bitrate: u32,
        #[serde(default = "default_serial_baud")]
        serial_baud: u32,
    },
    /// The simulated arm on an in-process bus.
    Sim,
}

impl std::str::FromStr for BusConfig {
    type Err = ConfigError;

    /// `socketcan:can0`, `slcan:/dev/ttyACM0` (optionally `@BITRATE`), `sim`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || {
            ConfigError::Invalid(format!(
                "bus {s:?}: expected socketcan:IFACE, slcan:DEVICE[@BITRATE] or sim"
            ))
        };
        match s.split_once(':') {
            Some(("socketcan", iface)) if !iface.is_empty() => Ok(BusConfig::Socketcan {
                interface: iface.into(),
            }),
            Some(("slcan", rest)) if !rest.is_empty() => {
                let (device, bitrate) = match rest.rsplit_once('@') {
                    Some((d, b)) => (d, b.parse().map_err(|_| bad())?),
                    None => (rest, default_bitrate()),
                };
                Ok(BusConfig::Slcan {
                    device: device.into(),
                    bitrate,
                    serial_baud: default_serial_baud(),
                })
            }
            None if s == "sim" => Ok(BusConfig::Sim),
            _ => Err(bad()),
        }
    }
}

/// Silence handling (see `safety::Watchdog`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WatchdogConfig {
    /// No fresh action for this long: hold the current position.
    pub hold_after_ms: u64,
    /// No fresh action for this long: disable the motors.
    pub disable_after_ms: u64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            hold_after_ms: 200,
            disable_after_ms: 2000,
        }
    }
}

fn default_control_hz() -> f64 {
    200.0
}
fn default_speed() -> u8 {
    100
}
fn default_gripper_effort() -> u16 {
    1000
}
fn default_enable_timeout_ms() -> u64 {
    5000
}
fn default_enable_retry_ms() -> u64 {
    10
}
fn default_bitrate() -> u32 {
    1_000_000
}
fn default_serial_baud() -> u32 {
    115_200
}

impl ArmConfig {
    pub fn new(name: &str, bus: BusConfig) -> Self {
        Self {
            name: name.to_string(),
            bus,
            speed_percent: default_speed(),
            gripper_effort: default_gripper_effort(),
            enable_timeout_ms: default_enable_timeout_ms(),
            enable_retry_ms: default_enable_retry_ms(),
        }
    }
}

impl PiperConfig {
    /// One simulated arm with default limits (tests, `fibvla-piper sim`).
    pub fn single_sim() -> Self {
        Self {
            control_hz: default_control_hz(),
            arms: vec![ArmConfig::new("sim", BusConfig::Sim)],
            safety: SafetyConfig::default(),
            watchdog: WatchdogConfig::default(),
            sim: SimConfig::default(),
            bridge: BridgeConfig::default(),
            cameras: vec![CameraConfig::test_pattern("cam_high", 224, 224)],
        }
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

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
            if a.speed_percent > 100 {
                return bad(format!(
                    "arm {}: speed_percent = {} > 100",
                    a.name, a.speed_percent
                ));
            }
            if a.gripper_effort > 5000 {
                return bad(format!(
                    "arm {}: gripper_effort = {} > 5000",
                    a.name, a.gripper_effort
                ));
            }
            if a.enable_retry_ms == 0 || a.enable_timeout_ms < a.enable_retry_ms {
                return bad(format!(
                    "arm {}: need 0 < enable_retry_ms <= enable_timeout_ms",
                    a.name
                ));
            }
        }
        self.safety.validate().map_err(ConfigError::Invalid)?;
        let w = &self.watchdog;
        if w.hold_after_ms == 0 || w.disable_after_ms <= w.hold_after_ms {
            return bad("watchdog: need 0 < hold_after_ms < disable_after_ms".into());
        }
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

    const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs");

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
    fn bus_specs_parse() {
        assert_eq!(
            "socketcan:can1".parse::<BusConfig>().unwrap(),
            BusConfig::Socketcan {
                interface: "can1".into()
            }
        );
        assert_eq!(
            "slcan:/dev/ttyACM0@500000".parse::<BusConfig>().unwrap(),
            BusConfig::Slcan {
                device: "/dev/ttyACM0".into(),
                bitrate: 500_000,
                serial_baud: 115_200
            }
        );
        assert_eq!("sim".parse::<BusConfig>().unwrap(), BusConfig::Sim);
        for bad in ["", "can0", "socketcan:", "slcan:/dev/x@fast", "pcan:1"] {
            assert!(bad.parse::<BusConfig>().is_err(), "{bad}");
        }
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
