//! Environments by name, for CLIs and configs.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::env::{EnvError, Environment};
use super::reach::{self, ReachConfig, ReachEnv};
use super::scene::SceneCameraConfig;
use super::shell_game::{self, ShellGameConfig, ShellGameEnv};

/// Registered names, in a stable order.
pub fn env_names() -> &'static [&'static str] {
    &[reach::NAME, shell_game::NAME]
}

/// Overrides applied on top of an environment's default configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvOptions {
    /// Image width in pixels for every camera (default: the env's).
    pub width: Option<u32>,
    /// Image height in pixels for every camera (default: the env's).
    pub height: Option<u32>,
    /// Add (true) or drop (false) the wrist camera (default: the env's).
    pub wrist_camera: Option<bool>,
    /// A (partial) env-specific config object, e.g. `{"draw_links": false}`
    /// for `ShellGameConfig`; unknown fields are an error. Applied first, so
    /// the camera options above win.
    pub config: Option<serde_json::Value>,
}

impl EnvOptions {
    fn apply(&self, camera: &mut SceneCameraConfig) {
        if let Some(w) = self.width {
            camera.width = w;
        }
        if let Some(h) = self.height {
            camera.height = h;
        }
        if let Some(wrist) = self.wrist_camera {
            camera.wrist = wrist;
        }
    }

    fn config<T: DeserializeOwned + Default>(&self, env: &str) -> Result<T, EnvError> {
        match &self.config {
            None => Ok(T::default()),
            Some(v) => serde_json::from_value(v.clone()).map_err(|e| EnvError::InvalidConfig {
                env: env.into(),
                reason: e.to_string(),
            }),
        }
    }
}

/// Builds the environment registered as `name` with `options` applied
/// ([`EnvError::UnknownEnv`] for a name not in [`env_names`]).
pub fn make_env(name: &str, options: &EnvOptions) -> Result<Box<dyn Environment>, EnvError> {
    match name {
        reach::NAME => {
            let mut cfg: ReachConfig = options.config(name)?;
            options.apply(&mut cfg.camera);
            Ok(Box::new(ReachEnv::new(cfg)?))
        }
        shell_game::NAME => Ok(Box::new(make_shell_game(options)?)),
        _ => Err(EnvError::UnknownEnv {
            name: name.into(),
            known: env_names().join(", "),
        }),
    }
}

/// `shell-game` as its own type, for tools that need its layouts (the
/// probe replays a seed's layout with another cue).
pub fn make_shell_game(options: &EnvOptions) -> Result<ShellGameEnv, EnvError> {
    let mut cfg: ShellGameConfig = options.config(shell_game::NAME)?;
    options.apply(&mut cfg.camera);
    ShellGameEnv::new(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_builds_and_reports_itself() {
        for name in env_names() {
            let env = make_env(name, &EnvOptions::default()).unwrap();
            assert_eq!(env.spec().name, *name);
        }
    }

    #[test]
    fn options_override_cameras_and_config() {
        let opts = EnvOptions {
            width: Some(32),
            wrist_camera: Some(true),
            config: Some(serde_json::json!({"max_steps": 40, "camera": {"height": 48}})),
            ..EnvOptions::default()
        };
        let mut env = make_env("shell-game", &opts).unwrap();
        let spec = env.spec();
        assert_eq!(spec.max_steps, 40);
        assert_eq!(spec.cameras.len(), 2);
        let f = env.reset(0);
        assert_eq!(f.images[1].1.dimensions(), (32, 48));
    }

    #[test]
    fn unknown_names_and_bad_configs_are_typed_errors() {
        assert!(matches!(
            make_env("nope", &EnvOptions::default()),
            Err(EnvError::UnknownEnv { .. })
        ));
        let typo = EnvOptions {
            config: Some(serde_json::json!({"cue_step": 4})),
            ..EnvOptions::default()
        };
        assert!(matches!(
            make_env("shell-game", &typo),
            Err(EnvError::InvalidConfig { .. })
        ));
        let tiny = EnvOptions {
            width: Some(2),
            ..EnvOptions::default()
        };
        assert!(make_env("reach", &tiny).is_err());
    }
}
