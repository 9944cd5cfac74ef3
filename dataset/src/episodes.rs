//! Finding a dataset's episode files, fingerprinting them, and writing each episode's
//! outputs into a directory that appears whole or not at all.

use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use models::geometry::RigConfig;
use models::npy::NpyArray;

use crate::DatasetError;

/// One episode file of the dataset.
#[derive(Debug, Clone)]
pub struct EpisodeFile {
    /// The file.
    pub path: PathBuf,
    /// The file name without its extension: names the episode's output directory.
    pub stem: String,
    /// The file name with its extension.
    pub file_name: String,
    /// Size in bytes.
    pub size: u64,
    /// Modification time, nanoseconds since the Unix epoch (0 where the OS has none).
    pub mtime_ns: u128,
}

impl EpisodeFile {
    /// What identifies this input for resuming: a changed file is recomputed.
    pub fn fingerprint(&self) -> serde_json::Value {
        serde_json::json!({
            "file": self.file_name,
            "size": self.size,
            "mtime_ns": self.mtime_ns.to_string(),
        })
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `*.hdf5` and `*.h5` files directly in `dir`, in natural order (`episode_2` before
/// `episode_10`).
pub fn list(dir: &Path) -> Result<Vec<EpisodeFile>, DatasetError> {
    if !dir.is_dir() {
        return Err(DatasetError::NotADirectory {
            path: dir.to_path_buf(),
        });
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let entry = entry.map_err(io_err(dir))?;
        let path = entry.path();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if !matches!(ext.as_deref(), Some("hdf5" | "h5")) {
            continue;
        }
        let meta = entry.metadata().map_err(io_err(&path))?;
        if !meta.is_file() {
            continue;
        }
        let (Some(stem), Some(file_name)) = (
            path.file_stem().and_then(|s| s.to_str()).map(str::to_owned),
            path.file_name().and_then(|s| s.to_str()).map(str::to_owned),
        ) else {
            return Err(DatasetError::Argument(format!(
                "{}: episode file names must be UTF-8",
                path.display()
            )));
        };
        if stem.starts_with('.') {
            continue;
        }
        let mtime_ns = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos());
        out.push(EpisodeFile {
            path,
            stem,
            file_name,
            size: meta.len(),
            mtime_ns,
        });
    }
    if out.is_empty() {
        return Err(DatasetError::NoEpisodes {
            path: dir.to_path_buf(),
        });
    }
    out.sort_by_cached_key(|e| natural_key(&e.stem));
    if let Some(w) = out.windows(2).find(|w| w[0].stem == w[1].stem) {
        return Err(DatasetError::Argument(format!(
            "{} and {} would write the same output directory {:?}",
            w[0].file_name, w[1].file_name, w[0].stem
        )));
    }
    Ok(out)
}

/// Digit runs compare as numbers, the rest as text.
fn natural_key(s: &str) -> Vec<(String, u128)> {
    let mut key = Vec::new();
    let mut text = String::new();
    let mut chars = s.chars().peekable();
    while let Some(&c) = chars.peek() {
        if c.is_ascii_digit() {
            let mut n: u128 = 0;
            while let Some(&d) = chars.peek().filter(|d| d.is_ascii_digit()) {
                n = n
                    .saturating_mul(10)
                    .saturating_add(u128::from(d as u8 - b'0'));
                chars.next();
            }
            key.push((std::mem::take(&mut text), n));
        } else {
            text.push(c);
            chars.next();
        }
    }
    key.push((text, 0));
    key
}

/// The rig from `--rig FILE`, or the built-in ALOHA layout.
pub fn load_rig(path: Option<&Path>) -> Result<RigConfig, DatasetError> {
    let Some(path) = path else {
        return Ok(RigConfig::aloha());
    };
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    RigConfig::from_toml_str(&text).map_err(|source| DatasetError::Rig {
        path: path.to_path_buf(),
        source,
    })
}

/// Creates `dir` (and parents) if needed.
pub fn ensure_dir(dir: &Path) -> Result<(), DatasetError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))
}

/// An episode's output directory under construction: files go into `out/.NAME.partial`,
/// which [`StagedDir::commit`] renames to `out/NAME`. Dropped uncommitted, it is removed; a
/// killed run's leftover is removed by the next run that stages the same episode.
pub struct StagedDir {
    tmp: PathBuf,
    target: PathBuf,
    committed: bool,
}

impl StagedDir {
    /// Stages `out/NAME`, removing a killed run's leftover staging directory first.
    pub fn create(out: &Path, name: &str) -> Result<Self, DatasetError> {
        let tmp = out.join(format!(".{name}.partial"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        Ok(Self {
            tmp,
            target: out.join(name),
            committed: false,
        })
    }

    /// The staging directory, where the episode's files go.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Replaces `out/NAME` (if any) with the staged directory.
    pub fn commit(mut self) -> Result<(), DatasetError> {
        if self.target.exists() {
            std::fs::remove_dir_all(&self.target).map_err(io_err(&self.target))?;
        }
        std::fs::rename(&self.tmp, &self.target).map_err(io_err(&self.target))?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.committed {
            // Best effort: the next run removes what is left.
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// Removes an episode's stale outputs (its input changed and can no longer be read).
pub fn remove_stale(out: &Path, name: &str) -> Result<(), DatasetError> {
    let dir = out.join(name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    }
    Ok(())
}

/// Writes an f32 array (through a temporary file and a rename).
pub fn write_npy(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), DatasetError> {
    NpyArray::from_f32(shape, data)
        .write(path)
        .map_err(|source| DatasetError::Npy {
            path: path.to_path_buf(),
            source,
        })
}

/// Reads an .npy array as f32: its shape and its data.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), DatasetError> {
    let err = |source| DatasetError::Npy {
        path: path.to_path_buf(),
        source,
    };
    let a = NpyArray::read(path).map_err(err)?;
    let data = a.to_f32().map_err(err)?;
    Ok((a.shape, data))
}

/// Pretty JSON with a trailing newline, written through a temporary file and a rename.
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), DatasetError> {
    let mut text = serde_json::to_string_pretty(value).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    text.push('\n');
    midmoe_plot::write_atomic(path, text.as_bytes()).map_err(|e| match e {
        midmoe_plot::PlotError::Io { path, source } => DatasetError::Io { path, source },
        other => DatasetError::Plot(other),
    })
}

/// Reads and parses a JSON file.
pub fn read_json(path: &Path) -> Result<serde_json::Value, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// The camera models and arm bases a simulator recorded with the episode at `path`
/// (`midmoe_episode::world_cameras`: `/world/cameras/<cam>/{intrinsics, world_from_camera}`,
/// `/world/arm_bases`; written by `midmoe demos`), for the cameras named, as
/// `models::geometry`'s; `Ok(None)` for an episode without them (a real
/// robot's), which then takes the rig. A `/world` group that is there but incomplete is an
/// error naming what is missing.
#[cfg(feature = "hdf5")]
pub fn recorded_cameras(
    path: &Path,
    names: &[&str],
) -> Result<Option<models::geometry::RecordedCameras>, String> {
    use models::geometry::{Bimanual, PinholeCamera, PoeArm, RecordedCamera, RecordedCameras};
    use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

    let Some(world) = midmoe_episode::world_cameras(path, names)? else {
        return Ok(None);
    };
    let pose = |p: &[f64; 7]| {
        Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            UnitQuaternion::from_quaternion(Quaternion::new(p[3], p[4], p[5], p[6])),
        )
    };
    let arms = Bimanual {
        arm: PoeArm::vx300s(),
        left_base: pose(&world.arm_bases[0]),
        right_base: pose(&world.arm_bases[1]),
    };
    let cameras = world
        .cameras
        .into_iter()
        .map(|c| RecordedCamera {
            frames: c
                .world_from_camera
                .iter()
                .map(|p| PinholeCamera {
                    name: c.name.clone(),
                    width: c.width as u32,
                    height: c.height as u32,
                    fx: c.intrinsics[0],
                    fy: c.intrinsics[4],
                    cx: c.intrinsics[2],
                    cy: c.intrinsics[5],
                    world_from_camera: pose(p),
                })
                .collect(),
            name: c.name,
        })
        .collect();
    Ok(Some(RecordedCameras { arms, cameras }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_puts_two_before_ten() {
        let mut names = vec!["episode_10", "episode_2", "episode_1", "b", "a_3"];
        names.sort_by_key(|n| natural_key(n));
        assert_eq!(names, ["a_3", "b", "episode_1", "episode_2", "episode_10"]);
    }
}
