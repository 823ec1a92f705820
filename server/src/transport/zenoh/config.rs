//! `[zenoh]` settings → a `zenoh::Config`. Discovery is off unless asked
//! for, so a server never advertises itself beyond its listen endpoints.

use super::error::ZenohError;
use crate::config::ZenohConfig;

/// The zenoh config, and the endpoints it listens on. A `tcp/IP:0`
/// endpoint gets a free port picked here: zenoh's stable API cannot report
/// the port it bound.
pub fn zenoh_config(c: &ZenohConfig) -> Result<(zenoh::Config, Vec<String>), ZenohError> {
    let mut z = zenoh::Config::default();
    let mut listen = Vec::new();
    let mut set = |key: &str, value: String| {
        z.insert_json5(key, &value)
            .map_err(|e| ZenohError::Config(format!("{key} = {value}: {e}")))
    };
    match c.mode.as_str() {
        "peer" => {
            listen = c
                .listen
                .iter()
                .map(|e| with_free_port(e))
                .collect::<Result<_, _>>()?;
            set("mode", json(&"peer"))?;
            set("listen/endpoints", json(&listen))?;
        }
        "client" => {
            if c.connect.is_empty() && !c.multicast_scouting {
                return Err(ZenohError::Config(
                    "zenoh.mode = \"client\" needs zenoh.connect (e.g. a zenohd router \
                     at tcp/HOST:7447) or zenoh.multicast_scouting = true"
                        .into(),
                ));
            }
            // A client does not listen; `listen` is ignored.
            set("mode", json(&"client"))?;
        }
        other => {
            return Err(ZenohError::Config(format!(
                "zenoh.mode = {other:?}: use \"peer\" or \"client\""
            )))
        }
    }
    set("connect/endpoints", json(&c.connect))?;
    let scout = c.multicast_scouting.to_string();
    set("scouting/multicast/enabled", scout.clone())?;
    // Gossip spreads our locators to peers of peers: off with scouting.
    set("scouting/gossip/enabled", scout)?;
    Ok((z, listen))
}

/// `tcp/127.0.0.1:0` → `tcp/127.0.0.1:<a free port>`; other endpoints
/// unchanged. (Another process could take the port before zenoh binds it;
/// zenoh then fails to start and says so.)
fn with_free_port(endpoint: &str) -> Result<String, ZenohError> {
    let Some(rest) = endpoint.strip_prefix("tcp/") else {
        return Ok(endpoint.to_string());
    };
    let (addr, tail) = rest.split_at(rest.find(['?', '#']).unwrap_or(rest.len()));
    match addr.parse::<std::net::SocketAddr>() {
        Ok(a) if a.port() == 0 => {
            let port = std::net::TcpListener::bind(a)
                .and_then(|l| l.local_addr())
                .map_err(|e| ZenohError::Config(format!("listen {endpoint}: {e}")))?
                .port();
            Ok(format!(
                "tcp/{}{tail}",
                std::net::SocketAddr::new(a.ip(), port)
            ))
        }
        _ => Ok(endpoint.to_string()),
    }
}

/// A JSON5 value for `insert_json5` (strings and string lists cannot fail
/// to serialize).
fn json<T: serde::Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(mode: &str, connect: &[&str]) -> ZenohConfig {
        ZenohConfig {
            mode: mode.into(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..ZenohConfig::default()
        }
    }

    #[test]
    fn builds_hermetic_configs() {
        let (z, listen) = zenoh_config(&cfg("peer", &[])).unwrap();
        assert_eq!(listen, ["tcp/127.0.0.1:7447"]);
        let s = format!("{z}");
        assert!(s.contains("127.0.0.1:7447"), "{s}");
        let (_, listen) = zenoh_config(&cfg("client", &["tcp/127.0.0.1:7448"])).unwrap();
        assert!(listen.is_empty());
        let mut any = cfg("peer", &[]);
        any.listen = vec!["tcp/127.0.0.1:0".into(), "tcp/[::]:7447".into()];
        let (_, listen) = zenoh_config(&any).unwrap();
        assert!(!listen[0].ends_with(":0") && listen[0].starts_with("tcp/127.0.0.1:"));
        assert_eq!(listen[1], "tcp/[::]:7447");
        let e = zenoh_config(&cfg("client", &[])).unwrap_err();
        assert!(e.to_string().contains("zenoh.connect"));
        assert!(zenoh_config(&cfg("router", &[])).is_err());
        let mut bad = cfg("peer", &[]);
        bad.listen = vec!["nonsense".into()];
        assert!(zenoh_config(&bad).is_err());
    }
}
