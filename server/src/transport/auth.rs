//! Optional API-key authentication, shared by every transport. Accepts
//! `Authorization: Bearer <key>`, `Authorization: Api-Key <key>` (what
//! openpi-client sends) or `x-api-key: <key>`.

use std::collections::HashSet;
use std::sync::Arc;

/// The accepted API keys, cheap to clone; empty: authentication off.
#[derive(Debug, Clone, Default)]
pub struct ApiKeys {
    keys: Arc<HashSet<String>>,
}

/// Why a request was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// The request carried no key.
    #[error(
        "missing API key: send `Authorization: Bearer <key>` (or `Api-Key <key>`, or `x-api-key`)"
    )]
    Missing,
    /// The key is not one of the accepted ones.
    #[error("invalid API key")]
    Invalid,
}

impl ApiKeys {
    /// The set of `keys` (duplicates collapse).
    pub fn new(keys: &[String]) -> Self {
        Self {
            keys: Arc::new(keys.iter().cloned().collect()),
        }
    }

    /// Whether keys are required, i.e. any are configured.
    pub fn enabled(&self) -> bool {
        !self.keys.is_empty()
    }

    /// One accepted key, for a replica to present to another replica of
    /// its fleet (they share their keys); `None` when authentication is off.
    pub fn any(&self) -> Option<&str> {
        self.keys.iter().next().map(String::as_str)
    }

    /// Extracts the key from an `authorization` header value.
    pub fn from_authorization(value: &str) -> &str {
        let v = value.trim();
        for scheme in ["Bearer ", "bearer ", "Api-Key ", "api-key ", "ApiKey "] {
            if let Some(k) = v.strip_prefix(scheme) {
                return k.trim();
            }
        }
        v
    }

    /// Checks the presented key (if any). Returns the key as the client's
    /// identity when authentication is on.
    pub fn check(&self, presented: Option<&str>) -> Result<Option<String>, AuthError> {
        if !self.enabled() {
            return Ok(None);
        }
        let key = presented
            .filter(|k| !k.is_empty())
            .ok_or(AuthError::Missing)?;
        // Compare against every key without early exit on the first byte.
        let ok = self.keys.iter().fold(false, |acc, k| {
            acc | constant_time_eq(k.as_bytes(), key.as_bytes())
        });
        if ok {
            Ok(Some(format!("key:{}", &key[..key.len().min(6)])))
        } else {
            Err(AuthError::Invalid)
        }
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemes_and_refusals() {
        let k = ApiKeys::new(&["s3cret".into()]);
        assert_eq!(ApiKeys::from_authorization("Bearer s3cret"), "s3cret");
        assert_eq!(ApiKeys::from_authorization("Api-Key s3cret"), "s3cret");
        assert!(k.check(Some("s3cret")).unwrap().is_some());
        assert_eq!(k.check(Some("nope")), Err(AuthError::Invalid));
        assert_eq!(k.check(None), Err(AuthError::Missing));
        assert_eq!(ApiKeys::default().check(None), Ok(None));
    }
}
