//! The model shipped inside the binary (none yet): written once to the
//! cache directory so `fibvla serve` needs no download and no path.

use std::path::PathBuf;

/// The directory of the embedded checkpoint, if the binary carries one.
pub fn materialize() -> Result<Option<PathBuf>, String> {
    Ok(None)
}
