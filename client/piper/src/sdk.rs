//! piper_sdk's public calls, by name, to the frames they put on the bus.
//!
//! `fibvla-piper frames` is this module with a command line around it, and the
//! SDK-generated vectors are replayed through it, so what the CLI prints is
//! what the SDK would have sent. Names are the SDK method names in kebab case
//! (`MotionCtrl_2` → `motion-ctrl-2`); trailing arguments take the SDK's
//! defaults; integers accept decimal or `0x` hex.

use thiserror::Error;

use super::command::{
    Command, GripperCtrl, JointMitCtrl, MasterSlaveConfig, MotionCtrl1, MotionCtrl2,
};
use super::error::RangeError;
use super::frame::CanFrame;

/// Why an SDK call given by name and text arguments cannot be turned into frames.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SdkCallError {
    /// No call (or alias) of that name in [`CALLS`].
    #[error("unknown command {0:?}; `fibvla-piper frames --help` lists them")]
    UnknownCall(String),
    /// Too few or too many arguments.
    #[error("{call}: expected {expected} but got {got} values (usage: {usage})")]
    Arity {
        /// The call's name.
        call: &'static str,
        /// How many were expected, e.g. `"2 to 4"`.
        expected: String,
        /// How many were given.
        got: usize,
        /// The call's [`CallSpec::usage`].
        usage: String,
    },
    /// An argument that is not an integer, or does not fit its type.
    #[error("{call}: {arg} = {value:?} is not {what}")]
    BadNumber {
        /// The call's name.
        call: &'static str,
        /// The argument's name.
        arg: &'static str,
        /// The text given for it.
        value: String,
        /// What it should be, e.g. `"a byte (0..=255)"`.
        what: &'static str,
    },
    /// The values parse but the SDK would refuse them.
    #[error("{call}")]
    Range {
        /// The call's name.
        call: &'static str,
        /// The refusal.
        #[source]
        source: RangeError,
    },
}

/// One SDK call: its kebab name, the argument names, how many are required,
/// the defaults of the optional rest.
pub struct CallSpec {
    /// Kebab-case SDK method name, e.g. `joint-ctrl`.
    pub name: &'static str,
    /// Other names accepted for the call.
    pub aliases: &'static [&'static str],
    /// Argument names in SDK order.
    pub args: &'static [&'static str],
    /// Defaults of the trailing optional arguments (the last `defaults.len()` of `args`).
    pub defaults: &'static [i64],
    /// One-line description for `--help`.
    pub help: &'static str,
}

impl CallSpec {
    fn required(&self) -> usize {
        self.args.len() - self.defaults.len()
    }

    /// `name req… [opt=default]…`, as shown in errors and help.
    pub fn usage(&self) -> String {
        let req = self.required();
        let mut s = self.name.to_string();
        for (i, a) in self.args.iter().enumerate() {
            if i < req {
                s.push_str(&format!(" {a}"));
            } else {
                s.push_str(&format!(" [{a}={}]", self.defaults[i - req]));
            }
        }
        s
    }
}

macro_rules! spec {
    ($name:literal, [$($alias:literal),*], [$($arg:literal),*], [$($def:expr),*], $help:literal) => {
        CallSpec { name: $name, aliases: &[$($alias),*], args: &[$($arg),*], defaults: &[$($def),*], help: $help }
    };
}

/// Every SDK call this module knows.
pub const CALLS: &[CallSpec] = &[
    spec!(
        "joint-ctrl",
        [],
        ["J1", "J2", "J3", "J4", "J5", "J6"],
        [],
        "JointCtrl: joint targets, 0.001 deg"
    ),
    spec!(
        "end-pose-ctrl",
        [],
        ["X", "Y", "Z", "RX", "RY", "RZ"],
        [],
        "EndPoseCtrl: 0.001 mm / 0.001 deg"
    ),
    spec!(
        "gripper-ctrl",
        [],
        ["STROKE", "EFFORT", "CODE", "SET_ZERO"],
        [0, 0, 0, 0],
        "GripperCtrl: 0.001 mm, 0.001 N*m, code 0..3, set_zero 0|0xAE"
    ),
    spec!(
        "motion-ctrl-1",
        [],
        ["EMERGENCY_STOP", "TRACK_CTRL", "GRAG_TEACH_CTRL"],
        [0, 0, 0],
        "MotionCtrl_1 (0x150)"
    ),
    spec!(
        "motion-ctrl-2",
        [],
        [
            "CTRL_MODE",
            "MOVE_MODE",
            "SPEED",
            "MIT_MODE",
            "RESIDENCE_TIME",
            "INSTALLATION_POS"
        ],
        [1, 1, 50, 0, 0, 0],
        "MotionCtrl_2 (0x151)"
    ),
    spec!(
        "mode-ctrl",
        [],
        ["CTRL_MODE", "MOVE_MODE", "SPEED", "MIT_MODE"],
        [1, 1, 50, 0],
        "ModeCtrl = MotionCtrl_2 without B4/B5"
    ),
    spec!(
        "enable-arm",
        [],
        ["MOTOR", "ENABLE_FLAG"],
        [7, 2],
        "EnableArm: motor 1..6, 7 = all"
    ),
    spec!(
        "disable-arm",
        [],
        ["MOTOR", "ENABLE_FLAG"],
        [7, 1],
        "DisableArm: motor 1..6, 7 = all"
    ),
    spec!(
        "emergency-stop",
        [],
        ["CODE"],
        [0],
        "EmergencyStop: 1 stop, 2 resume (the arm falls)"
    ),
    spec!("reset-piper", [], [], [], "ResetPiper = EmergencyStop(2)"),
    spec!(
        "move-c-axis-update-ctrl",
        ["move-c"],
        ["INSTRUCTION_NUM"],
        [0],
        "MoveCAxisUpdateCtrl (0x158)"
    ),
    spec!(
        "joint-mit-ctrl",
        [],
        ["MOTOR", "POS", "VEL", "KP", "KD", "T"],
        [],
        "JointMitCtrl: floats (rad, rad/s, kp, kd, N*m)"
    ),
    spec!(
        "master-slave-config",
        [],
        [
            "LINKAGE",
            "FEEDBACK_OFFSET",
            "CTRL_OFFSET",
            "LINKAGE_OFFSET"
        ],
        [],
        "MasterSlaveConfig (0x470): 0xFA leader, 0xFC follower"
    ),
    spec!(
        "search-motor-max-angle-spd-acc-limit",
        ["search-motor-limits"],
        ["MOTOR", "CONTENT"],
        [1, 1],
        "SearchMotorMaxAngleSpdAccLimit (0x472)"
    ),
    spec!(
        "search-all-motor-max-angle-spd",
        [],
        [],
        [],
        "SearchAllMotorMaxAngleSpd: 6 x 0x472"
    ),
    spec!(
        "search-all-motor-max-acc-limit",
        [],
        [],
        [],
        "SearchAllMotorMaxAccLimit: 6 x 0x472"
    ),
    spec!(
        "search-piper-firmware-version",
        ["search-firmware"],
        [],
        [],
        "SearchPiperFirmwareVersion (0x4AF)"
    ),
    spec!(
        "piper-init",
        [],
        [],
        [],
        "PiperInit: the 12 limit queries + firmware request"
    ),
];

/// The call named `name` or having it as an alias.
pub fn find(name: &str) -> Option<&'static CallSpec> {
    CALLS
        .iter()
        .find(|c| c.name == name || c.aliases.contains(&name))
}

/// Parses an SDK integer: decimal or `0x` hex, optionally negative.
pub fn parse_int(s: &str) -> Option<i64> {
    let t = s.trim().replace('_', "");
    let (neg, body) = match t.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, t.strip_prefix('+').unwrap_or(&t)),
    };
    let v = match body.strip_prefix("0x").or_else(|| body.strip_prefix("0X")) {
        Some(hex) => i64::from_str_radix(hex, 16).ok()?,
        None if body.bytes().all(|b| b.is_ascii_digit()) && !body.is_empty() => {
            body.parse().ok()?
        }
        None => return None,
    };
    Some(if neg { -v } else { v })
}

struct Args<'a> {
    spec: &'static CallSpec,
    given: &'a [String],
}

impl Args<'_> {
    fn raw(&self, i: usize) -> Result<i64, SdkCallError> {
        match self.given.get(i) {
            Some(s) => parse_int(s).ok_or_else(|| SdkCallError::BadNumber {
                call: self.spec.name,
                arg: self.spec.args[i],
                value: s.clone(),
                what: "an integer (decimal or 0x hex)",
            }),
            None => Ok(self.spec.defaults[i - self.spec.required()]),
        }
    }

    fn int<T: TryFrom<i64>>(&self, i: usize, what: &'static str) -> Result<T, SdkCallError> {
        let v = self.raw(i)?;
        T::try_from(v).map_err(|_| SdkCallError::BadNumber {
            call: self.spec.name,
            arg: self.spec.args[i],
            value: v.to_string(),
            what,
        })
    }

    fn u8(&self, i: usize) -> Result<u8, SdkCallError> {
        self.int(i, "a byte (0..=255)")
    }

    fn i32(&self, i: usize) -> Result<i32, SdkCallError> {
        self.int(i, "a 32-bit signed integer")
    }

    fn float(&self, i: usize) -> Result<f64, SdkCallError> {
        let s = &self.given[i];
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| SdkCallError::BadNumber {
                call: self.spec.name,
                arg: self.spec.args[i],
                value: s.clone(),
                what: "a finite number",
            })
    }

    fn i32x6(&self) -> Result<[i32; 6], SdkCallError> {
        let mut v = [0; 6];
        for (i, x) in v.iter_mut().enumerate() {
            *x = self.i32(i)?;
        }
        Ok(v)
    }
}

/// The commands an SDK call sends, validated as the SDK validates them.
pub fn commands(name: &str, given: &[String]) -> Result<Vec<Command>, SdkCallError> {
    let spec = find(name).ok_or_else(|| SdkCallError::UnknownCall(name.to_string()))?;
    if given.len() < spec.required() || given.len() > spec.args.len() {
        let expected = if spec.defaults.is_empty() {
            spec.args.len().to_string()
        } else {
            format!("{} to {}", spec.required(), spec.args.len())
        };
        return Err(SdkCallError::Arity {
            call: spec.name,
            expected,
            got: given.len(),
            usage: spec.usage(),
        });
    }
    let a = Args { spec, given };
    let cmds = match spec.name {
        "joint-ctrl" => Command::joint_ctrl(a.i32x6()?).to_vec(),
        "end-pose-ctrl" => Command::end_pose_ctrl(a.i32x6()?).to_vec(),
        "gripper-ctrl" => vec![Command::GripperCtrl(GripperCtrl {
            grippers_angle: a.i32(0)?,
            grippers_effort: a.int(1, "an effort 0..=5000")?,
            status_code: a.u8(2)?,
            set_zero: a.u8(3)?,
        })],
        "motion-ctrl-1" => vec![Command::MotionCtrl1(MotionCtrl1 {
            emergency_stop: a.u8(0)?,
            track_ctrl: a.u8(1)?,
            grag_teach_ctrl: a.u8(2)?,
        })],
        "motion-ctrl-2" | "mode-ctrl" => {
            let six = spec.name == "motion-ctrl-2";
            vec![Command::MotionCtrl2(MotionCtrl2 {
                ctrl_mode: a.u8(0)?,
                move_mode: a.u8(1)?,
                move_spd_rate_ctrl: a.u8(2)?,
                mit_mode: a.u8(3)?,
                residence_time: if six { a.u8(4)? } else { 0 },
                installation_pos: if six { a.u8(5)? } else { 0 },
            })]
        }
        "enable-arm" | "disable-arm" => vec![Command::MotorEnable {
            motor_num: a.u8(0)?,
            enable_flag: a.u8(1)?,
        }],
        "emergency-stop" => vec![Command::MotionCtrl1(MotionCtrl1 {
            emergency_stop: a.u8(0)?,
            ..Default::default()
        })],
        "reset-piper" => vec![Command::MotionCtrl1(MotionCtrl1 {
            emergency_stop: 0x02,
            ..Default::default()
        })],
        "move-c-axis-update-ctrl" => vec![Command::MoveCPoint {
            instruction_num: a.u8(0)?,
        }],
        "joint-mit-ctrl" => {
            let motor = a.u8(0)?;
            let m = JointMitCtrl::from_floats(
                motor,
                a.float(1)?,
                a.float(2)?,
                a.float(3)?,
                a.float(4)?,
                a.float(5)?,
            )
            .map_err(|source| SdkCallError::Range {
                call: spec.name,
                source,
            })?;
            vec![Command::JointMit(m)]
        }
        "master-slave-config" => vec![Command::MasterSlaveConfig(MasterSlaveConfig {
            linkage_config: a.u8(0)?,
            feedback_offset: a.u8(1)?,
            ctrl_offset: a.u8(2)?,
            linkage_offset: a.u8(3)?,
        })],
        "search-motor-max-angle-spd-acc-limit" => vec![Command::SearchMotorLimits {
            motor_num: a.u8(0)?,
            search_content: a.u8(1)?,
        }],
        "search-all-motor-max-angle-spd" => search_all(1),
        "search-all-motor-max-acc-limit" => search_all(2),
        "search-piper-firmware-version" => vec![Command::FirmwareRequest],
        "piper-init" => {
            let mut v = search_all(1);
            v.extend(search_all(2));
            v.push(Command::FirmwareRequest);
            v
        }
        _ => return Err(SdkCallError::UnknownCall(name.to_string())),
    };
    for c in &cmds {
        c.validate().map_err(|source| SdkCallError::Range {
            call: spec.name,
            source,
        })?;
    }
    Ok(cmds)
}

fn search_all(content: u8) -> Vec<Command> {
    (1..=6)
        .map(|m| Command::SearchMotorLimits {
            motor_num: m,
            search_content: content,
        })
        .collect()
}

/// The frames an SDK call puts on the bus, in order.
pub fn frames(name: &str, given: &[String]) -> Result<Vec<CanFrame>, SdkCallError> {
    Ok(commands(name, given)?.iter().map(Command::encode).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn parses_decimal_and_hex() {
        assert_eq!(parse_int("0xAD"), Some(0xAD));
        assert_eq!(parse_int("-11459"), Some(-11459));
        assert_eq!(parse_int("0X1f"), Some(31));
        assert_eq!(parse_int("1.5"), None);
        assert_eq!(parse_int(""), None);
        assert_eq!(parse_int("-"), None);
        assert_eq!(parse_int("0x"), None);
    }

    #[test]
    fn bad_input_is_a_typed_error() {
        assert!(matches!(
            frames("joint-ctrl", &s(&["1", "2"])),
            Err(SdkCallError::Arity { .. })
        ));
        assert!(matches!(
            frames("joint-ctrl", &s(&["1", "2", "3", "4", "5", "x"])),
            Err(SdkCallError::BadNumber { .. })
        ));
        assert!(matches!(
            frames("enable-arm", &s(&["300"])),
            Err(SdkCallError::BadNumber { .. })
        ));
        assert!(matches!(
            frames("enable-arm", &s(&["8"])),
            Err(SdkCallError::Range { .. })
        ));
        assert!(matches!(
            frames("nope", &[]),
            Err(SdkCallError::UnknownCall(_))
        ));
        assert!(matches!(
            frames("joint-mit-ctrl", &s(&["1", "nan", "0", "0", "0", "0"])),
            Err(SdkCallError::BadNumber { .. })
        ));
        assert!(matches!(
            frames("piper-init", &s(&["1"])),
            Err(SdkCallError::Arity { .. })
        ));
    }

    #[test]
    fn every_spec_is_reachable_and_has_consistent_defaults() {
        for c in CALLS {
            assert!(c.defaults.len() <= c.args.len(), "{}", c.name);
            assert!(find(c.name).is_some());
            let given: Vec<String> = (0..c.required()).map(|_| "1".to_string()).collect();
            // Required args of 1 are valid for every call except the value-set ones.
            let r = commands(c.name, &given);
            assert!(
                !matches!(
                    r,
                    Err(SdkCallError::UnknownCall(_)) | Err(SdkCallError::Arity { .. })
                ),
                "{}: {r:?}",
                c.name
            );
        }
    }
}
