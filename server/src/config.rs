//! The server configuration: one TOML file (the embedded
//! `configs/default.toml` unless `--config` is given), overridden by CLI
//! flags and environment variables, validated once at start-up into
//! [`ServerConfig`].

use crate::engine::EngineConfig;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::net::{AddrParseError, SocketAddr};
use std::path::PathBuf;
use thiserror::Error;

/// A name that travels in an HTTP header and a Zenoh key unchanged.
fn is_header_safe(s: &str) -> bool {
    s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
}

/// The embedded default configuration (what `fibvla serve` uses with no
/// `--config`).
pub const DEFAULT_CONFIG: &str = include_str!("../../configs/default.toml");

/// A configuration the server cannot run with. Every variant names the key
/// (or file) that is wrong. Clone and PartialEq because [`EngineError`]
/// carries it; hence foreign errors that are neither (I/O, candle) are kept
/// as their text.
///
/// [`EngineError`]: crate::engine::EngineError
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// The configuration text is not valid TOML for [`ServerConfig`].
    #[error("invalid configuration: {0}")]
    Toml(#[from] toml::de::Error),
    /// A configuration file is not valid TOML for [`ServerConfig`].
    #[error("{}: invalid configuration: {source}", path.display())]
    TomlFile {
        /// The file.
        path: PathBuf,
        /// The parse error, with its position.
        source: toml::de::Error,
    },
    /// A configuration file could not be read.
    #[error("cannot read {}: {reason}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error's text.
        reason: String,
    },
    /// A TLS certificate or key file named by `<section>.tls_cert`/`tls_key`.
    #[error("{door} TLS file {}: {reason}", path.display())]
    TlsFile {
        /// The door whose file it is: `gRPC` or `HTTP`.
        door: &'static str,
        /// The file named.
        path: PathBuf,
        /// Why it could not be read.
        reason: String,
    },
    /// A `<section>.listen` that is not a socket address.
    #[error("{section}.listen = {value:?} is not HOST:PORT ({source})")]
    Listen {
        /// The section: `grpc`, `http` or `openpi`.
        section: &'static str,
        /// The value given.
        value: String,
        /// The parse error.
        source: AddrParseError,
    },
    /// A key that takes one of a few values.
    #[error("{key} = {value:?}: use {allowed}")]
    Choice {
        /// The key, in full (`section.key`).
        key: &'static str,
        /// The value given.
        value: String,
        /// The values it takes, as worded for the message.
        allowed: &'static str,
    },
    /// `model.device` names a CUDA device that could not be opened.
    #[error("model.device = {device:?}: {reason}")]
    Device {
        /// The value given.
        device: String,
        /// Why the CUDA device could not be opened.
        reason: String,
    },
    /// A key that must be set is empty.
    #[error("{key} must not be empty")]
    Empty {
        /// The key, in full.
        key: &'static str,
    },
    /// Only one of `<section>.tls_cert` and `<section>.tls_key` is set.
    #[error("{section}.tls_cert and {section}.tls_key must be set together")]
    TlsHalf {
        /// The section: `grpc` or `http`.
        section: &'static str,
    },
    /// A bound on one or more keys, stated in full (naming them).
    #[error("{0}")]
    Bound(&'static str),
    /// `engine.noise_scale` (the value given) is not finite or is out of range.
    #[error(
        "engine.noise_scale = {0}: use a finite scale within 0..={max}",
        max = crate::model::config::MAX_NOISE_SCALE
    )]
    NoiseScale(f32),
    /// `[engine.rtc]`, from its own check (which names the key).
    #[error("{0}")]
    Rtc(crate::engine::rtc::RtcSettingError),
    /// An `openpi.cameras` entry names a camera the model does not have.
    #[error("openpi.cameras.{key:?} = {camera:?}: the model's cameras are {cameras:?}")]
    UnknownCamera {
        /// The openpi observation key.
        key: String,
        /// The camera it names.
        camera: String,
        /// The model's cameras.
        cameras: Vec<String>,
    },
    /// Two `openpi.cameras` entries map to the same model camera.
    #[error("openpi.cameras: {first:?} and {second:?} both map to camera {camera:?}")]
    SharedCamera {
        /// One observation key.
        first: String,
        /// The other observation key.
        second: String,
        /// The camera both name.
        camera: String,
    },
    /// `openpi.steps_per_request` exceeds the model's chunk length.
    #[error("openpi.steps_per_request = {steps} exceeds the model's chunk length {chunk}")]
    StepsPerRequest {
        /// The value given, in control steps.
        steps: u32,
        /// The model's chunk length, in actions.
        chunk: u32,
    },
}

/// The server's whole configuration (the TOML file), one field per section.
/// Every section and key is optional: missing ones take their defaults.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// `[model]`: the checkpoint and the device.
    pub model: ModelConfig,
    /// `[engine]`: sessions, sampling and inference settings.
    pub engine: EngineConfig,
    /// `[grpc]`: the gRPC server.
    pub grpc: GrpcConfig,
    /// `[http]`: the HTTP server (health, metrics, dashboard).
    pub http: HttpConfig,
    /// `[openpi]`: the openpi-compatible websocket server.
    pub openpi: OpenpiConfig,
    /// `[zenoh]`: the Zenoh transport.
    pub zenoh: ZenohConfig,
    /// `[log]`: log format and filter.
    pub log: LogConfig,
    /// `[auth]`: API keys.
    pub auth: AuthConfig,
    /// `[fleet]`: this replica's place among several.
    pub fleet: FleetConfig,
}

/// `[model]`: which checkpoint to load, and where to run it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// A LeRobot pi0 / FibVLA checkpoint directory. Empty: the model
    /// embedded in the binary.
    pub checkpoint: String,
    /// `cpu`, `cuda` or `cuda:N` (CUDA needs a build with `--features cuda`).
    pub device: String,
    /// A `tokenizer.json` to use instead of the checkpoint's own (LeRobot's
    /// SmolVLA checkpoints ship none: they name the VLM's). Empty: the
    /// checkpoint directory's.
    pub tokenizer: String,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            checkpoint: String::new(),
            device: "cpu".into(),
            tokenizer: String::new(),
        }
    }
}

impl ModelConfig {
    /// The candle device `device` names.
    pub fn device(&self) -> Result<candle_core::Device, ConfigError> {
        let d = self.device.trim();
        let ordinal = match d {
            "" | "cpu" => return Ok(candle_core::Device::Cpu),
            "cuda" => 0,
            _ => d
                .strip_prefix("cuda:")
                .and_then(|n| n.parse::<usize>().ok())
                .ok_or_else(|| ConfigError::Choice {
                    key: "model.device",
                    value: d.to_string(),
                    allowed: "\"cpu\", \"cuda\" or \"cuda:N\"",
                })?,
        };
        candle_core::Device::new_cuda(ordinal).map_err(|e| ConfigError::Device {
            device: d.to_string(),
            // Only a CPU build needs telling how to get CUDA.
            reason: if cfg!(feature = "cuda") {
                e.to_string()
            } else {
                format!("{e} (build with `--features cuda`)")
            },
        })
    }
}

/// `[grpc]`: the gRPC server's address, message limit and TLS.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct GrpcConfig {
    /// HOST:PORT; empty disables gRPC.
    pub listen: String,
    /// Largest request or reply message accepted, in bytes.
    pub max_message_bytes: usize,
    /// PEM files; both set enables TLS.
    pub tls_cert: String,
    /// PEM private key for `tls_cert`.
    pub tls_key: String,
}

impl Default for GrpcConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            max_message_bytes: 16 * 1024 * 1024,
            tls_cert: String::new(),
            tls_key: String::new(),
        }
    }
}

/// `[http]`: the HTTP server's address and TLS.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct HttpConfig {
    /// HOST:PORT; empty disables HTTP.
    pub listen: String,
    /// PEM certificate chain; set together with `tls_key` to enable TLS.
    pub tls_cert: String,
    /// PEM private key for `tls_cert`.
    pub tls_key: String,
}

impl Default for HttpConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            tls_cert: String::new(),
            tls_key: String::new(),
        }
    }
}

/// Where the openpi observation's fields are.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct OpenpiKeys {
    /// Key of the state vector ("a/b" for nested maps).
    pub state: String,
    /// Key of the instruction text.
    pub prompt: String,
}

impl Default for OpenpiKeys {
    fn default() -> Self {
        Self {
            state: "observation/state".into(),
            prompt: "prompt".into(),
        }
    }
}

/// `[openpi]`: the openpi-compatible websocket server and how its
/// observations map onto the model's inputs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct OpenpiConfig {
    /// HOST:PORT; empty disables the openpi websocket server.
    pub listen: String,
    /// "libero" or "aloha": fills `cameras` and `keys` when they are empty.
    pub preset: String,
    /// Control steps a client executes between requests (openpi clients
    /// send no step numbers). 0: the session's execute_steps.
    pub steps_per_request: u32,
    /// openpi observation key ("a/b" for nested maps) → model camera. A
    /// preset maps by camera name where the model has it, else by position.
    pub cameras: BTreeMap<String, String>,
    /// Where the state and prompt are in an observation.
    pub keys: OpenpiKeys,
    /// Prompt used when an observation has none.
    pub default_prompt: String,
}

impl Default for OpenpiConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8000".into(),
            preset: "libero".into(),
            steps_per_request: 0,
            cameras: BTreeMap::new(),
            keys: OpenpiKeys::default(),
            default_prompt: String::new(),
        }
    }
}

/// `[zenoh]`: the Zenoh session and the keys it serves.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohConfig {
    /// Zenoh endpoints to listen on (e.g. "tcp/127.0.0.1:7447"); empty
    /// listens nowhere (useful with `connect`).
    pub listen: Vec<String>,
    /// Routers or peers to connect to.
    pub connect: Vec<String>,
    /// "peer" (default) or "client" (join a zenohd router).
    pub mode: String,
    /// Key-expression prefix: `<prefix>/<session>/obs`, …
    pub prefix: String,
    /// Multicast scouting (off by default: nothing leaves the host unless
    /// configured).
    pub multicast_scouting: bool,
    /// Whether the Zenoh transport runs at all.
    pub enabled: bool,
    /// Fleet mode: one replica of several behind Zenoh routers. It
    /// announces itself (a liveliness token `<prefix>/@fleet/<replica>`),
    /// answers only the opens placed on it, and declares each of its
    /// sessions' keys on their own, so that no other replica receives
    /// them (docs/fleet.md). Off: one server answers every session.
    pub fleet: bool,
    /// Fleet mode: a drain first moves each Zenoh session to another live
    /// replica, where it continues bit-exact (off: the sessions finish
    /// their episodes here).
    pub handoff: bool,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        Self {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: Vec::new(),
            mode: "peer".into(),
            prefix: "fibvla".into(),
            multicast_scouting: false,
            enabled: true,
            fleet: false,
            handoff: false,
        }
    }
}

/// `[log]`: how logs are written.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// "text" or "json".
    pub format: String,
    /// An EnvFilter directive, e.g. "info" or "fibvla=debug,info".
    pub level: String,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            format: "text".into(),
            level: "info".into(),
        }
    }
}

/// One replica among several behind a balancer or a Zenoh router.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FleetConfig {
    /// This replica's name in logs, `/v1/info` and the `x-fibvla-replica`
    /// reply header; empty: the host name.
    pub replica: String,
    /// After SIGTERM the replica drains: not ready, no new sessions, its
    /// open sessions still served until they close or this many seconds
    /// pass (a second signal stops at once).
    pub drain_timeout_s: f64,
    /// The gRPC URL of the balancer in front of the replicas
    /// (`http://HOST:PORT`): a draining replica first hands each open
    /// session through it to another replica, where it continues
    /// bit-exact. Empty: no handoff, sessions finish here.
    pub handoff_to: String,
}

impl Default for FleetConfig {
    fn default() -> Self {
        Self {
            replica: String::new(),
            drain_timeout_s: 30.0,
            handoff_to: String::new(),
        }
    }
}

impl FleetConfig {
    /// The configured name, else the host name, else "fibvla".
    pub fn replica_name(&self) -> String {
        if !self.replica.is_empty() {
            return self.replica.clone();
        }
        std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "fibvla".into())
    }
}

/// `[auth]`: the API keys clients must present.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// Accepted API keys; empty: no authentication. Health endpoints stay
    /// open either way.
    pub api_keys: Vec<String>,
}

fn parse_addr(section: &'static str, value: &str) -> Result<Option<SocketAddr>, ConfigError> {
    if value.is_empty() {
        return Ok(None);
    }
    value
        .parse()
        .map(Some)
        .map_err(|source| ConfigError::Listen {
            section,
            value: value.to_string(),
            source,
        })
}

/// `value` if it is one of `allowed`.
fn choice(
    key: &'static str,
    value: &str,
    allowed: &[&str],
    wording: &'static str,
) -> Result<(), ConfigError> {
    if allowed.contains(&value) {
        return Ok(());
    }
    Err(ConfigError::Choice {
        key,
        value: value.to_string(),
        allowed: wording,
    })
}

/// Listen addresses resolved from the config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Addresses {
    /// gRPC address; `None`: gRPC disabled.
    pub grpc: Option<SocketAddr>,
    /// HTTP address; `None`: HTTP disabled.
    pub http: Option<SocketAddr>,
    /// openpi websocket address; `None`: openpi disabled.
    pub openpi: Option<SocketAddr>,
}

impl ServerConfig {
    /// Parses TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        Ok(toml::from_str(text)?)
    }

    /// Reads a config file, or the embedded default.
    pub fn load(path: Option<&PathBuf>) -> Result<Self, ConfigError> {
        match path {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| ConfigError::Read {
                    path: p.clone(),
                    reason: e.to_string(),
                })?;
                toml::from_str(&text).map_err(|source| ConfigError::TomlFile {
                    path: p.clone(),
                    source,
                })
            }
            None => Self::from_toml(DEFAULT_CONFIG),
        }
    }

    /// Checks every section; returns the parsed listen addresses.
    pub fn validate(&self) -> Result<Addresses, ConfigError> {
        self.engine.validate()?;
        if !(self.fleet.drain_timeout_s.is_finite() && self.fleet.drain_timeout_s >= 0.0) {
            return Err(ConfigError::Bound(
                "fleet.drain_timeout_s must be a finite number of seconds, 0 or more",
            ));
        }
        if !self.fleet.replica.is_empty() && !is_header_safe(&self.fleet.replica) {
            return Err(ConfigError::Bound(
                "fleet.replica must be at most 64 characters of A-Z, a-z, 0-9, '-', '_' or '.'",
            ));
        }
        let handoff = &self.fleet.handoff_to;
        let handoff_ok = handoff.is_empty()
            || (handoff.starts_with("http://")
                && handoff.parse::<tonic::codegen::http::Uri>().is_ok());
        if !handoff_ok {
            return Err(ConfigError::Bound(
                "fleet.handoff_to must be empty or the balancer's gRPC URL, http://HOST:PORT",
            ));
        }
        if self.zenoh.handoff && !self.zenoh.fleet {
            return Err(ConfigError::Bound(
                "zenoh.handoff moves sessions between the replicas of a fleet: it needs zenoh.fleet = true",
            ));
        }
        let addrs = Addresses {
            grpc: parse_addr("grpc", &self.grpc.listen)?,
            http: parse_addr("http", &self.http.listen)?,
            openpi: parse_addr("openpi", &self.openpi.listen)?,
        };
        choice(
            "log.format",
            &self.log.format,
            &["text", "json"],
            "\"text\" or \"json\"",
        )?;
        choice(
            "zenoh.mode",
            &self.zenoh.mode,
            &["peer", "client"],
            "\"peer\" or \"client\"",
        )?;
        if self.zenoh.enabled && self.zenoh.prefix.is_empty() {
            return Err(ConfigError::Empty {
                key: "zenoh.prefix",
            });
        }
        choice(
            "openpi.preset",
            &self.openpi.preset,
            &["", "libero", "aloha"],
            "\"libero\", \"aloha\" or \"\"",
        )?;
        for (section, cert, key) in [
            ("grpc", &self.grpc.tls_cert, &self.grpc.tls_key),
            ("http", &self.http.tls_cert, &self.http.tls_key),
        ] {
            if cert.is_empty() != key.is_empty() {
                return Err(ConfigError::TlsHalf { section });
            }
        }
        if self.grpc.max_message_bytes < 1024 {
            return Err(ConfigError::Bound(
                "grpc.max_message_bytes must be at least 1024",
            ));
        }
        if self.auth.api_keys.iter().any(|k| k.is_empty()) {
            return Err(ConfigError::Bound(
                "auth.api_keys must not contain empty keys",
            ));
        }
        Ok(addrs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_default_parses_and_validates() {
        let c = ServerConfig::load(None).unwrap();
        let a = c.validate().unwrap();
        assert!(a.grpc.is_some() && a.http.is_some() && a.openpi.is_some());
        assert_eq!(c.openpi.preset, "libero");
    }

    #[test]
    fn shipped_configs_parse() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        for name in ["default.toml", "libero.toml", "pi0.toml"] {
            let p = dir.join(name);
            if p.exists() {
                let c = ServerConfig::load(Some(&p)).unwrap_or_else(|e| panic!("{name}: {e}"));
                c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            }
        }
    }

    #[test]
    fn errors_name_the_key() {
        let e = ServerConfig::from_toml("[grpc]\nlisten = 5\n").unwrap_err();
        assert!(e.to_string().contains("listen"), "{e}");
        let e = ServerConfig::from_toml("[nope]\n").unwrap_err();
        assert!(e.to_string().contains("nope"), "{e}");
        let mut c = ServerConfig::default();
        c.http.listen = "localhost".into();
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("http.listen"));
        for bad in ["haproxy:50050", "http://", "grpc://lb:1", "http://a b"] {
            let mut c = ServerConfig::default();
            c.fleet.handoff_to = bad.into();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("fleet.handoff_to"), "{bad}: {e}");
        }
        let mut c = ServerConfig::default();
        c.fleet.handoff_to = "http://fibvla-haproxy:50050".into();
        c.validate().unwrap();
    }
}
