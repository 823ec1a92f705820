//! Reads recorded episode datasets (format version 1, docs/episodes.md):
//! `meta.json` plus one safetensors file per episode. The server reads the
//! format from its document and does not link the client crate that writes
//! it.

use super::TrainError;
use safetensors::{Dtype, SafeTensors};
use serde::Deserialize;
use std::path::Path;

/// One camera of a dataset, as `meta.json` lists it.
#[derive(Debug, Clone, Deserialize)]
pub struct CameraMeta {
    /// The camera's name (the model's camera it feeds).
    pub name: String,
    /// Frame width, in pixels.
    pub width: u32,
    /// Frame height, in pixels.
    pub height: u32,
}

/// One episode of a dataset, as `meta.json` lists it.
#[derive(Debug, Clone, Deserialize)]
pub struct EpisodeMeta {
    /// Its safetensors file, relative to the dataset directory.
    pub file: String,
    /// Number of control steps.
    pub length: usize,
    /// Whether the episode's task was accomplished.
    pub success: bool,
    /// The instruction given for the episode.
    pub instruction: String,
}

/// A dataset's `meta.json` (docs/episodes.md).
#[derive(Debug, Clone, Deserialize)]
pub struct DatasetMeta {
    /// Format version; this reader knows 1.
    pub format_version: u32,
    /// Name of the environment that recorded it.
    pub env: String,
    /// The cameras, in the order the episode files store them.
    pub cameras: Vec<CameraMeta>,
    /// Length of a state vector.
    pub state_dim: usize,
    /// Length of an action vector.
    pub action_dim: usize,
    /// Control rate, in steps per second.
    pub fps: f64,
    /// The episodes.
    pub episodes: Vec<EpisodeMeta>,
}

/// One episode in memory: frames per camera (`T` RGB frames, HWC), states
/// and actions, row `t` being control step `t`.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The instruction given for the episode.
    pub instruction: String,
    /// `(camera, width, height, T·H·W·3 bytes)`.
    pub cameras: Vec<(String, u32, u32, Vec<u8>)>,
    /// State vector of each step.
    pub states: Vec<Vec<f32>>,
    /// Action taken at each step.
    pub actions: Vec<Vec<f32>>,
}

impl Episode {
    /// Number of control steps, `T`.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Camera `c`'s frame at step `t`.
    pub fn frame(&self, c: usize, t: usize) -> &[u8] {
        let (_, w, h, data) = &self.cameras[c];
        let n = *w as usize * *h as usize * 3;
        &data[t * n..(t + 1) * n]
    }
}

fn bad(path: &Path, why: impl Into<String>) -> TrainError {
    TrainError::Dataset {
        path: path.display().to_string(),
        why: why.into(),
    }
}

/// Reads and checks `meta.json` in the dataset directory `dir`; fails if it
/// cannot be read or parsed, or has another format version.
pub fn read_meta(dir: &Path) -> Result<DatasetMeta, TrainError> {
    let path = dir.join("meta.json");
    let text = std::fs::read_to_string(&path).map_err(|e| {
        bad(
            &path,
            format!("{e} (a dataset without meta.json is incomplete)"),
        )
    })?;
    let meta: DatasetMeta = serde_json::from_str(&text).map_err(|e| bad(&path, e.to_string()))?;
    if meta.format_version != 1 {
        return Err(bad(
            &path,
            format!(
                "format_version {} (this reader knows 1)",
                meta.format_version
            ),
        ));
    }
    if meta.episodes.is_empty() {
        return Err(bad(&path, "no episodes"));
    }
    Ok(meta)
}

fn f32_rows(
    st: &SafeTensors,
    name: &str,
    t: usize,
    width: usize,
    path: &Path,
) -> Result<Vec<Vec<f32>>, TrainError> {
    let view = st
        .tensor(name)
        .map_err(|_| bad(path, format!("missing tensor {name}")))?;
    if view.dtype() != Dtype::F32 || view.shape() != [t, width] {
        return Err(bad(
            path,
            format!(
                "{name} is {:?} {:?}, expected F32 [{t}, {width}]",
                view.dtype(),
                view.shape()
            ),
        ));
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(values.chunks(width).map(<[f32]>::to_vec).collect())
}

/// Reads episode `e` of a dataset, checking it against `meta`.
pub fn read_episode(
    dir: &Path,
    meta: &DatasetMeta,
    e: &EpisodeMeta,
) -> Result<Episode, TrainError> {
    let path = dir.join(&e.file);
    let bytes = std::fs::read(&path).map_err(|err| bad(&path, err.to_string()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|err| bad(&path, err.to_string()))?;
    let t = e.length;
    if t == 0 {
        return Err(bad(&path, "an episode of length 0"));
    }
    let states = f32_rows(&st, "observation.state", t, meta.state_dim, &path)?;
    let actions = f32_rows(&st, "action", t, meta.action_dim, &path)?;
    let mut cameras = Vec::with_capacity(meta.cameras.len());
    for cam in &meta.cameras {
        let name = format!("observation.images.{}", cam.name);
        let view = st
            .tensor(&name)
            .map_err(|_| bad(&path, format!("missing tensor {name}")))?;
        let want = [t, cam.height as usize, cam.width as usize, 3];
        if view.dtype() != Dtype::U8 || view.shape() != want {
            return Err(bad(
                &path,
                format!(
                    "{name} is {:?} {:?}, expected U8 {want:?}",
                    view.dtype(),
                    view.shape()
                ),
            ));
        }
        cameras.push((
            cam.name.clone(),
            cam.width,
            cam.height,
            view.data().to_vec(),
        ));
    }
    Ok(Episode {
        instruction: e.instruction.clone(),
        cameras,
        states,
        actions,
    })
}
