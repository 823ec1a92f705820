//! One episode ⇄ one safetensors file; `meta.json` reading.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use super::{
    CameraFrames, DatasetMeta, Episode, EpisodeError, ACTION_TENSOR, FORMAT_VERSION, IMAGE_PREFIX,
    META_FILE, STATE_TENSOR,
};

/// `episode_000042.safetensors`: zero-padded so names sort in order.
pub fn episode_file_name(index: usize) -> String {
    format!("episode_{index:06}.safetensors")
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes `ep` to `path` as one safetensors episode file (tensors and
/// `__metadata__` as in `docs/episodes.md`), through `<path>.tmp` and a
/// rename so a crash never leaves a partial file under the real name.
pub fn write_episode(path: &Path, ep: &Episode) -> Result<(), EpisodeError> {
    let st_err = |source| EpisodeError::SafeTensors {
        path: path.to_path_buf(),
        source,
    };
    let state = f32_bytes(&ep.state);
    let action = f32_bytes(&ep.action);
    let mut views = vec![
        (
            STATE_TENSOR.to_string(),
            TensorView::new(Dtype::F32, vec![ep.len, ep.state_dim], &state).map_err(st_err)?,
        ),
        (
            ACTION_TENSOR.to_string(),
            TensorView::new(Dtype::F32, vec![ep.len, ep.action_dim], &action).map_err(st_err)?,
        ),
    ];
    for cam in &ep.cameras {
        let shape = vec![ep.len, cam.height as usize, cam.width as usize, 3];
        views.push((
            format!("{IMAGE_PREFIX}{}", cam.name),
            TensorView::new(Dtype::U8, shape, &cam.data).map_err(st_err)?,
        ));
    }
    let metadata = HashMap::from([
        ("format_version".to_string(), FORMAT_VERSION.to_string()),
        ("env".to_string(), ep.env.clone()),
        ("instruction".to_string(), ep.instruction.clone()),
        ("seed".to_string(), ep.seed.to_string()),
        ("success".to_string(), ep.success.to_string()),
    ]);
    let bytes = safetensors::serialize(views, Some(metadata)).map_err(st_err)?;
    // Through a sibling temp file and a rename, so a crash never leaves a
    // truncated episode; plain fs::write (not safetensors' own tempfile,
    // which is 0600) so the file gets the usual umask permissions.
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| EpisodeError::Io { path: p, source }
    };
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Validation context for one file.
struct Reader<'a> {
    path: &'a Path,
    st: SafeTensors<'a>,
    meta: HashMap<String, String>,
}

impl Reader<'_> {
    fn path(&self) -> PathBuf {
        self.path.to_path_buf()
    }

    fn meta(&self, key: &str) -> Result<&str, EpisodeError> {
        self.meta
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| EpisodeError::Metadata {
                path: self.path(),
                key: key.into(),
                reason: "missing".into(),
            })
    }

    fn parse<T: std::str::FromStr>(&self, key: &str) -> Result<T, EpisodeError> {
        let raw = self.meta(key)?;
        raw.parse().map_err(|_| EpisodeError::Metadata {
            path: self.path(),
            key: key.into(),
            reason: format!("cannot parse {raw:?}"),
        })
    }

    /// A tensor's data, checked for dtype and rank.
    fn tensor(
        &self,
        name: &str,
        dtype: Dtype,
        rank: usize,
    ) -> Result<(Vec<usize>, &[u8]), EpisodeError> {
        let view = self
            .st
            .tensor(name)
            .map_err(|_| EpisodeError::MissingTensor {
                path: self.path(),
                name: name.into(),
            })?;
        if view.dtype() != dtype {
            return Err(EpisodeError::Dtype {
                path: self.path(),
                name: name.into(),
                expected: if dtype == Dtype::F32 { "F32" } else { "U8" },
                found: format!("{:?}", view.dtype()),
            });
        }
        let shape = view.shape().to_vec();
        if shape.len() != rank {
            return Err(self.shape_err(name, shape, format!("expected rank {rank}")));
        }
        Ok((shape, view.data()))
    }

    fn shape_err(&self, name: &str, shape: Vec<usize>, reason: String) -> EpisodeError {
        EpisodeError::Shape {
            path: self.path(),
            name: name.into(),
            shape,
            reason,
        }
    }

    /// An `[T, D]` f32 tensor whose `T` must be `len` (if known).
    fn matrix(
        &self,
        name: &str,
        len: Option<usize>,
    ) -> Result<(usize, usize, Vec<f32>), EpisodeError> {
        let (shape, data) = self.tensor(name, Dtype::F32, 2)?;
        if shape[0] == 0 || len.is_some_and(|t| t != shape[0]) {
            return Err(self.shape_err(name, shape, "episode length mismatch or empty".into()));
        }
        let values = data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok((shape[0], shape[1], values))
    }
}

/// Reads and checks one episode file; cameras come back sorted by name.
/// Each defect is its own [`EpisodeError`] variant.
pub fn read_episode(path: &Path) -> Result<Episode, EpisodeError> {
    let bytes = std::fs::read(path).map_err(|source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let st_err = |source| EpisodeError::SafeTensors {
        path: path.to_path_buf(),
        source,
    };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(st_err)?;
    let st = SafeTensors::deserialize(&bytes).map_err(st_err)?;
    let r = Reader {
        path,
        st,
        meta: header.metadata().clone().unwrap_or_default(),
    };
    if let Some(v) = r.meta.get("format_version") {
        if v != &FORMAT_VERSION.to_string() {
            return Err(EpisodeError::Version {
                path: r.path(),
                found: v.clone(),
            });
        }
    }
    let (len, state_dim, state) = r.matrix(STATE_TENSOR, None)?;
    let (_, action_dim, action) = r.matrix(ACTION_TENSOR, Some(len))?;
    let mut names: Vec<String> =
        r.st.names()
            .into_iter()
            .filter(|n| n.starts_with(IMAGE_PREFIX))
            .map(str::to_string)
            .collect();
    names.sort();
    let mut cameras = Vec::new();
    for name in &names {
        let (shape, data) = r.tensor(name, Dtype::U8, 4)?;
        let camera = &name[IMAGE_PREFIX.len()..];
        if shape[0] != len || shape[3] != 3 || camera.is_empty() {
            return Err(r.shape_err(
                name,
                shape,
                format!("expected [{len}, H, W, 3] and a camera name"),
            ));
        }
        let (Ok(height), Ok(width)) = (u32::try_from(shape[1]), u32::try_from(shape[2])) else {
            return Err(r.shape_err(name, shape, "image too large".into()));
        };
        cameras.push(CameraFrames {
            name: camera.to_string(),
            width,
            height,
            data: data.to_vec(),
        });
    }
    if cameras.is_empty() {
        return Err(EpisodeError::MissingTensor {
            path: r.path(),
            name: format!("{IMAGE_PREFIX}<camera>"),
        });
    }
    let success = match r.meta("success")? {
        "true" => true,
        "false" => false,
        other => {
            return Err(EpisodeError::Metadata {
                path: r.path(),
                key: "success".into(),
                reason: format!("expected \"true\" or \"false\", got {other:?}"),
            })
        }
    };
    Ok(Episode {
        env: r.meta("env")?.to_string(),
        instruction: r.meta("instruction")?.to_string(),
        seed: r.parse("seed")?,
        success,
        len,
        cameras,
        state_dim,
        state,
        action_dim,
        action,
    })
}

/// Reads and checks a dataset directory's `meta.json` (missing or invalid:
/// `Io` / `Meta`; another format version: `Version`).
pub fn read_meta(dir: &Path) -> Result<DatasetMeta, EpisodeError> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| EpisodeError::Io {
        path: path.clone(),
        source,
    })?;
    // Check the version before the schema, so a future format reports
    // "unsupported version" rather than a confusing missing field.
    let raw: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| EpisodeError::Meta {
            path: path.clone(),
            source,
        })?;
    let version = raw
        .get("format_version")
        .and_then(serde_json::Value::as_u64);
    if version != Some(FORMAT_VERSION as u64) {
        return Err(EpisodeError::Version {
            path,
            found: raw
                .get("format_version")
                .map_or_else(|| "missing".into(), |v| v.to_string()),
        });
    }
    serde_json::from_value(raw).map_err(|source| EpisodeError::Meta { path, source })
}
