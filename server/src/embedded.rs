//! The model shipped inside the binary: FibVLA trained on the shell-game
//! memory task (`models/shell-game/fibvla-64-refine`, see its README), so that
//! `fibvla serve` with no flags serves a policy that does something visible
//! and `fibvla-sim run` plays against it. Written once to the cache
//! directory (the loader reads a directory, as for any checkpoint).

use std::path::{Path, PathBuf};
use thiserror::Error;

/// The embedded checkpoint could not be written to the cache directory.
#[derive(Debug, Error)]
#[error("cannot write the embedded model to {}: {source} (set FIBVLA_CACHE_DIR)", dir.display())]
pub struct MaterializeError {
    /// The cache directory it was to be written under.
    pub dir: PathBuf,
    /// The I/O error.
    pub source: std::io::Error,
}

/// The checkpoint's name, shown as the model in `PolicyInfo`.
pub const NAME: &str = "shell-game-fibvla";

macro_rules! shipped {
    ($($file:literal),* $(,)?) => {
        &[$(($file, include_bytes!(concat!("../../models/shell-game/fibvla-64-refine/", $file)) as &[u8])),*]
    };
}

/// Every file the loader reads, by name.
const FILES: &[(&str, &[u8])] = shipped![
    "config.json",
    "dims.json",
    "fibvla.json",
    "model.safetensors",
    "policy_preprocessor.json",
    "policy_preprocessor_step_5_normalizer_processor.safetensors",
    "tokenizer.json",
];

/// FNV-1a over names and contents: a new model gets a new directory, so a
/// stale copy is never served.
fn fingerprint() -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for (name, bytes) in FILES {
        for b in name.bytes().chain(bytes.iter().copied()) {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Writes the embedded checkpoint under `cache` (once) and returns its
/// directory.
pub fn materialize(cache: &Path) -> Result<PathBuf, MaterializeError> {
    let dir = cache
        .join("embedded")
        .join(format!("{:016x}", fingerprint()))
        .join(NAME);
    if FILES.iter().all(|(name, _)| dir.join(name).exists()) {
        return Ok(dir);
    }
    // Written beside the target and renamed: a concurrent start or a crash
    // never leaves a half-written checkpoint under the final name.
    let tmp = dir.with_extension(format!("tmp{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        std::fs::create_dir_all(&tmp)?;
        for (name, bytes) in FILES {
            std::fs::write(tmp.join(name), bytes)?;
        }
        match std::fs::rename(&tmp, &dir) {
            Err(_) if dir.exists() => std::fs::remove_dir_all(&tmp),
            r => r,
        }
    };
    match write() {
        Ok(()) => Ok(dir),
        Err(source) => Err(MaterializeError { dir, source }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Kernels, LoadedCheckpoint};

    #[test]
    fn the_embedded_model_loads_and_is_the_shell_game_policy() {
        let cache = tempfile::tempdir().unwrap();
        let dir = materialize(cache.path()).unwrap();
        // A second call reuses the directory.
        assert_eq!(materialize(cache.path()).unwrap(), dir);
        let ckpt = LoadedCheckpoint::load(&dir, &candle_core::Device::Cpu, Kernels::Fast).unwrap();
        let spec = ckpt.model.spec();
        assert_eq!(spec.cameras, vec!["top".to_string()]);
        assert_eq!((spec.state_dim, spec.action_dim), (2, 2));
        assert!(ckpt.model.uses_hindsight(), "trained hindsight weights");
    }
}
