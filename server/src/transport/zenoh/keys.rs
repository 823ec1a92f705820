//! The key-expression layout (see docs/zenoh.md):
//! `<prefix>/info` and `<prefix>/<session>/{obs,actions,error,open,infer,reset,close}`;
//! in fleet mode also `<prefix>/@fleet/<replica>` (a replica's liveliness
//! token and status) and `<prefix>/<session>/holder/<replica>` (the token
//! of the replica holding a session). `@fleet` is a verbatim chunk: no
//! `*` or `**` matches it, so it never collides with a session name.

use super::error::RequestError;

/// What a key under `<prefix>/<session>/` is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    Obs,
    Actions,
    Error,
    Open,
    Infer,
    Reset,
    Close,
}

impl Op {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Obs => "obs",
            Self::Actions => "actions",
            Self::Error => "error",
            Self::Open => "open",
            Self::Infer => "infer",
            Self::Reset => "reset",
            Self::Close => "close",
        }
    }
}

/// The key expressions under one prefix: `<prefix>/<session>/<op>`,
/// `<prefix>/info` and the fleet's `<prefix>/@fleet/<replica>`.
#[derive(Debug, Clone)]
pub struct Layout {
    prefix: String,
}

impl Layout {
    /// `prefix` without leading or trailing slashes.
    pub fn new(prefix: &str) -> Self {
        Self {
            prefix: prefix.trim_matches('/').to_string(),
        }
    }

    /// The policy-info queryable: `<prefix>/info`.
    pub fn info(&self) -> String {
        format!("{}/info", self.prefix)
    }

    /// The wildcard declaration for one operation: `<prefix>/*/<op>`.
    pub fn any_session(&self, op: Op) -> String {
        format!("{}/*/{}", self.prefix, op.as_str())
    }

    /// Replica `replica`'s liveliness token and status queryable.
    pub fn replica(&self, replica: &str) -> String {
        format!("{}/@fleet/{replica}", self.prefix)
    }

    /// Replica `replica`'s import queryable (handoff):
    /// `<prefix>/@fleet/<replica>/import`, which `@fleet/*` does not match.
    pub fn import(&self, replica: &str) -> String {
        format!("{}/@fleet/{replica}/import", self.prefix)
    }

    /// Every replica's token: `<prefix>/@fleet/*`.
    pub fn any_replica(&self) -> String {
        self.replica("*")
    }

    /// The token of the replica that holds `session`.
    pub fn holder(&self, session: &str, replica: &str) -> String {
        format!("{}/{session}/holder/{replica}", self.prefix)
    }

    /// The replica named by a concrete `<prefix>/@fleet/<replica>` key.
    pub fn replica_of<'k>(&self, key: &'k str) -> Option<&'k str> {
        key.strip_prefix(self.prefix.as_str())
            .and_then(|rest| rest.strip_prefix("/@fleet/"))
            .filter(|r| !r.is_empty() && !r.contains('/'))
    }

    /// Session `session`'s key for `op`: `<prefix>/<session>/<op>`.
    pub fn key(&self, session: &str, op: Op) -> String {
        format!("{}/{session}/{}", self.prefix, op.as_str())
    }

    /// The unchecked `<session>` chunk of `<prefix>/<session>/<op>`.
    pub fn raw_session<'k>(&self, key: &'k str, op: Op) -> Option<&'k str> {
        key.strip_prefix(self.prefix.as_str())
            .and_then(|rest| rest.strip_prefix('/'))
            .and_then(|rest| rest.strip_suffix(op.as_str()))
            .and_then(|rest| rest.strip_suffix('/'))
    }

    /// The session named by a concrete key `<prefix>/<session>/<op>`. The
    /// name must be a valid engine session id; wildcards (a query on
    /// `<prefix>/*/infer`) are refused rather than fanned out.
    pub fn session<'k>(&self, key: &'k str, op: Op) -> Result<&'k str, RequestError> {
        let bad = |reason: &str| RequestError::BadKey {
            key: key.to_string(),
            reason: reason.to_string(),
        };
        let name = self
            .raw_session(key, op)
            .ok_or_else(|| bad(&format!("expected {}", self.key("<session>", op))))?;
        if valid_session_name(name) {
            Ok(name)
        } else {
            Err(bad(
                "the session name must be 1-128 characters of A-Z a-z 0-9 - _ . (no wildcards)",
            ))
        }
    }
}

/// The engine's session-id rule, checked here so that a bad name is
/// reported against the key (and never used to build a reply key).
pub fn valid_session_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 128
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_session_names() {
        let l = Layout::new("/robots/fibvla/");
        assert_eq!(l.any_session(Op::Obs), "robots/fibvla/*/obs");
        assert_eq!(l.key("s1", Op::Actions), "robots/fibvla/s1/actions");
        assert_eq!(
            l.session("robots/fibvla/arm-0.a_b/obs", Op::Obs).unwrap(),
            "arm-0.a_b"
        );
        for bad in [
            "robots/fibvla/*/obs",
            "robots/fibvla/**/obs",
            "robots/fibvla//obs",
            "robots/fibvla/a b/obs",
            "robots/fibvla/a/b/obs",
            "robots/fibvla/s1/infer",
            "other/s1/obs",
        ] {
            let e = l.session(bad, Op::Obs).unwrap_err();
            assert!(e.to_string().contains(bad), "{e}");
        }
        assert!(!valid_session_name(&"x".repeat(129)));
        assert_eq!(l.replica("r1"), "robots/fibvla/@fleet/r1");
        assert_eq!(l.replica_of("robots/fibvla/@fleet/r1"), Some("r1"));
        assert_eq!(l.replica_of("robots/fibvla/@fleet/r1/x"), None);
        assert_eq!(l.replica_of("robots/fibvla/s1/obs"), None);
        assert_eq!(l.holder("s1", "r1"), "robots/fibvla/s1/holder/r1");
        assert_eq!(l.import("r1"), "robots/fibvla/@fleet/r1/import");
        assert_eq!(l.replica_of(&l.import("r1")), None);
    }
}
