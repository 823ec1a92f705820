//! Which openpi observation keys feed which model inputs: presets for
//! openpi's LIBERO and ALOHA clients, overridden by `[openpi.cameras]` and
//! `[openpi.keys]`, resolved once against the served model.

use super::msgpack::Value;
use crate::config::{ConfigError, OpenpiConfig, OpenpiKeys};
use crate::engine::PolicyInfo;

/// The camera keys openpi's example clients send, per preset.
fn preset_cameras(preset: &str) -> &'static [&'static str] {
    match preset {
        "libero" => &["observation/image", "observation/wrist_image"],
        "aloha" => &[
            "images/cam_high",
            "images/cam_low",
            "images/cam_left_wrist",
            "images/cam_right_wrist",
        ],
        _ => &[],
    }
}

/// (state, prompt) keys per preset.
fn preset_keys(preset: &str) -> (&'static str, &'static str) {
    match preset {
        "aloha" => ("state", "prompt"),
        _ => ("observation/state", "prompt"),
    }
}

/// The resolved mapping.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyMap {
    /// The preset the mapping came from (for messages).
    pub preset: String,
    /// (openpi key, model camera), in the model's camera order.
    pub cameras: Vec<(String, String)>,
    /// Key of the state vector ("a/b" for nested maps).
    pub state: String,
    /// Key of the instruction text.
    pub prompt: String,
}

fn last_segment(s: &str) -> &str {
    s.rsplit(['/', '.']).next().unwrap_or(s)
}

impl KeyMap {
    /// Resolves the config against the model. Preset cameras go to the
    /// model camera of the same name (last path segment: `images/cam_high`
    /// → `cam_high`, `observation/image` → `image`), the rest to the
    /// model's remaining cameras in order; keys a model has no camera for
    /// are ignored. No preset and no explicit map: each model camera is
    /// read from the key of its own name.
    pub fn resolve(config: &OpenpiConfig, info: &PolicyInfo) -> Result<Self, ConfigError> {
        let model = &info.cameras;
        let mut pairs: Vec<(String, String)> = Vec::new();
        if !config.cameras.is_empty() {
            for (key, cam) in &config.cameras {
                if !model.contains(cam) {
                    return Err(ConfigError::UnknownCamera {
                        key: key.clone(),
                        camera: cam.clone(),
                        cameras: model.clone(),
                    });
                }
                if let Some((other, _)) = pairs.iter().find(|(_, c)| c == cam) {
                    return Err(ConfigError::SharedCamera {
                        first: other.clone(),
                        second: key.clone(),
                        camera: cam.clone(),
                    });
                }
                pairs.push((key.clone(), cam.clone()));
            }
        } else if config.preset.is_empty() {
            pairs = model.iter().map(|c| (c.clone(), c.clone())).collect();
        } else {
            let keys = preset_cameras(&config.preset);
            let mut taken = vec![false; model.len()];
            let mut unmatched = Vec::new();
            for key in keys {
                match model
                    .iter()
                    .position(|c| last_segment(c) == last_segment(key))
                {
                    Some(i) if !taken[i] => {
                        taken[i] = true;
                        pairs.push((key.to_string(), model[i].clone()));
                    }
                    _ => unmatched.push(*key),
                }
            }
            let mut free = (0..model.len()).filter(|&i| !taken[i]);
            for key in unmatched {
                let Some(i) = free.next() else { break };
                pairs.push((key.to_string(), model[i].clone()));
            }
        }
        pairs.sort_by_key(|(_, c)| model.iter().position(|m| m == c));
        let (state, prompt) = preset_keys(&config.preset);
        let defaults = OpenpiKeys::default();
        // A key left at its default (or empty) follows the preset.
        let pick = |set: &str, default: &str, preset: &str| {
            if set.is_empty() || set == default {
                preset.to_string()
            } else {
                set.to_string()
            }
        };
        Ok(Self {
            preset: config.preset.clone(),
            cameras: pairs,
            state: pick(&config.keys.state, &defaults.state, state),
            prompt: pick(&config.keys.prompt, &defaults.prompt, prompt),
        })
    }
}

/// Finds `path` in an observation: the literal key first (openpi's LIBERO
/// keys contain `/`), else a nested map per `/`-separated prefix (ALOHA's
/// `images` → `cam_high`).
pub fn lookup<'v, 'a>(root: &'v Value<'a>, path: &str) -> Option<&'v Value<'a>> {
    if let Some(v) = root.get(path) {
        return Some(v);
    }
    for (i, _) in path.match_indices('/') {
        if let Some(inner) = root.get(&path[..i]) {
            if let Some(v) = lookup(inner, &path[i + 1..]) {
                return Some(v);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn info(cams: &[&str]) -> PolicyInfo {
        PolicyInfo {
            model: "m".into(),
            version: "v".into(),
            cameras: cams.iter().map(|c| c.to_string()).collect(),
            image_width: 32,
            image_height: 32,
            state_dim: 8,
            action_dim: 7,
            chunk_length: 50,
            execute_steps: 3,
            offsets: vec![1],
            sampling_scheme: "s".into(),
            fusion: "f".into(),
            state_history: false,
            reused_from_previous: 0,
            new_frames_per_request: 1,
            max_batch: 1,
        }
    }

    fn cfg(preset: &str) -> OpenpiConfig {
        OpenpiConfig {
            preset: preset.into(),
            ..Default::default()
        }
    }

    fn pairs(m: &KeyMap) -> Vec<(&str, &str)> {
        m.cameras
            .iter()
            .map(|(k, c)| (k.as_str(), c.as_str()))
            .collect()
    }

    #[test]
    fn libero_by_name_then_position() {
        let m = KeyMap::resolve(&cfg("libero"), &info(&["image", "wrist_image"])).unwrap();
        assert_eq!(
            pairs(&m),
            [
                ("observation/image", "image"),
                ("observation/wrist_image", "wrist_image")
            ]
        );
        assert_eq!(
            (m.state.as_str(), m.prompt.as_str()),
            ("observation/state", "prompt")
        );
        let m = KeyMap::resolve(&cfg("libero"), &info(&["top", "left", "right"])).unwrap();
        assert_eq!(
            pairs(&m),
            [
                ("observation/image", "top"),
                ("observation/wrist_image", "left")
            ]
        );
        let m = KeyMap::resolve(&cfg("libero"), &info(&["wrist_image", "front"])).unwrap();
        assert_eq!(
            pairs(&m),
            [
                ("observation/wrist_image", "wrist_image"),
                ("observation/image", "front")
            ]
        );
        let m = KeyMap::resolve(&cfg("libero"), &info(&["only"])).unwrap();
        assert_eq!(pairs(&m), [("observation/image", "only")]);
    }

    #[test]
    fn aloha_preset_and_keys() {
        let model = ["cam_high", "cam_left_wrist", "cam_right_wrist"];
        let m = KeyMap::resolve(&cfg("aloha"), &info(&model)).unwrap();
        assert_eq!(
            pairs(&m),
            [
                ("images/cam_high", "cam_high"),
                ("images/cam_left_wrist", "cam_left_wrist"),
                ("images/cam_right_wrist", "cam_right_wrist")
            ]
        );
        assert_eq!(m.state, "state");
        let m = KeyMap::resolve(&cfg("aloha"), &info(&["image", "wrist_image"])).unwrap();
        assert_eq!(
            pairs(&m),
            [
                ("images/cam_high", "image"),
                ("images/cam_low", "wrist_image")
            ]
        );
    }

    #[test]
    fn explicit_map_overrides_and_is_checked() {
        let mut c = cfg("aloha");
        c.cameras = BTreeMap::from([("rgb".to_string(), "wrist_image".to_string())]);
        c.keys.state = "joints".into();
        let m = KeyMap::resolve(&c, &info(&["image", "wrist_image"])).unwrap();
        assert_eq!(pairs(&m), [("rgb", "wrist_image")]);
        assert_eq!(m.state, "joints");
        c.cameras.insert("x".into(), "nope".into());
        let e = KeyMap::resolve(&c, &info(&["image", "wrist_image"])).unwrap_err();
        let e = e.to_string();
        assert!(e.contains("nope") && e.contains("openpi.cameras"), "{e}");
        let m = KeyMap::resolve(&cfg(""), &info(&["a", "b"])).unwrap();
        assert_eq!(pairs(&m), [("a", "a"), ("b", "b")]);
    }

    #[test]
    fn nested_and_literal_lookup() {
        // {"observation/image": 1, "images": {"cam_high": 2}}
        let buf = [
            0x82, 0xb1, b'o', b'b', b's', b'e', b'r', b'v', b'a', b't', b'i', b'o', b'n', b'/',
            b'i', b'm', b'a', b'g', b'e', 0x01, 0xa6, b'i', b'm', b'a', b'g', b'e', b's', 0x81,
            0xa8, b'c', b'a', b'm', b'_', b'h', b'i', b'g', b'h', 0x02,
        ];
        let v = super::super::msgpack::decode(&buf).unwrap();
        assert_eq!(lookup(&v, "observation/image"), Some(&Value::Int(1)));
        assert_eq!(lookup(&v, "images/cam_high"), Some(&Value::Int(2)));
        assert_eq!(lookup(&v, "images/cam_low"), None);
        assert_eq!(lookup(&v, "observation/state"), None);
    }
}
