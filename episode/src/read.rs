//! Reading an episode: [`Episode`], the ALOHA part (images of the same H, W for every camera,
//! `qpos` and `action` float32 or float64 `[T, D]` of one D; [`ReplayError::Compressed`] for
//! JPEG frames: decode them first), and [`world_cameras`], the camera models a simulator
//! recorded under `/world`.
//!
//! `qpos` and `action` are read into memory (as `f32`) at open; frames are read one at a time
//! with a hyperslab selection straight into the caller's buffer (no Rust allocation; see
//! `frame_reader` for what libhdf5 itself does). Each read takes the global HDF5 lock, so
//! readers on several threads take turns.

use std::path::{Path, PathBuf};

use hdf5::types::{FloatSize, IntSize, TypeDescriptor};

use crate::frame_reader::FrameReader;
use crate::{ACTION, ARM_BASES, QPOS, camera_names, world_camera};

/// Why an episode cannot be opened or read. Dataset names are HDF5 paths without the
/// leading `/`.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file is not a readable HDF5 file.
    #[error("{path}: not a readable HDF5 file (not HDF5, truncated or unreadable)")]
    Open {
        /// The file.
        path: PathBuf,
        /// The HDF5 library's error.
        #[source]
        source: hdf5::Error,
    },
    /// The image dataset holds JPEG-compressed frames; replay needs raw ones.
    #[error(
        "/{dataset} holds JPEG-compressed frames (an ALOHA episode saved with compress=True); \
         replay needs raw uint8 [T, H, W, 3] images: decode the episode first"
    )]
    Compressed {
        /// The dataset (HDF5 path without the leading `/`).
        dataset: String,
    },
    /// A dataset the ALOHA layout needs is absent.
    #[error("dataset /{dataset} is missing")]
    Missing {
        /// The dataset (HDF5 path without the leading `/`).
        dataset: String,
    },
    /// A dataset has another element type than the layout needs.
    #[error("/{dataset} has dtype {got}, want {want}")]
    WrongDtype {
        /// The dataset (HDF5 path without the leading `/`).
        dataset: String,
        /// The type needed, e.g. "uint8".
        want: &'static str,
        /// The type found.
        got: String,
    },
    /// A dataset has another number of dimensions than the layout needs.
    #[error("/{dataset} has shape {got:?} (rank {}), want rank {want}", got.len())]
    WrongRank {
        /// The dataset (HDF5 path without the leading `/`).
        dataset: String,
        /// Dimensions needed.
        want: usize,
        /// The shape found.
        got: Vec<usize>,
    },
    /// `want` is the shape the rest of the file implies; `because` says what fixed it.
    #[error("/{dataset} has shape {got:?}, want {want:?} ({because})")]
    WrongShape {
        /// The dataset (HDF5 path without the leading `/`).
        dataset: String,
        /// The shape needed.
        want: Vec<usize>,
        /// The shape found.
        got: Vec<usize>,
        /// What fixed the shape needed (e.g. the length of another dataset).
        because: &'static str,
    },
    /// The episode has no time steps.
    #[error("the episode has no time steps (T = 0)")]
    Empty,
    /// A replay of no cameras was asked for.
    #[error("no cameras asked for")]
    NoCameras,
    /// Reading a dataset failed.
    #[error("cannot read /{dataset}")]
    Read {
        /// The dataset (HDF5 path without the leading `/`).
        dataset: String,
        /// The HDF5 library's error.
        #[source]
        source: hdf5::Error,
    },
    /// A camera index past the episode's cameras.
    #[error("camera {camera} asked for, the episode has {cameras}")]
    NoSuchCamera {
        /// The index asked for.
        camera: usize,
        /// Cameras in the episode.
        cameras: usize,
    },
    /// A time step past the episode's end.
    #[error("time step {t} asked for, the episode has {len}")]
    NoSuchStep {
        /// The step asked for.
        t: usize,
        /// Steps in the episode.
        len: usize,
    },
    /// A frame buffer of the wrong size.
    #[error("frame buffer holds {got} bytes, a frame is {want} (H*W*3)")]
    WrongBuffer {
        /// Bytes a frame takes (H × W × 3).
        want: usize,
        /// Bytes the buffer holds.
        got: usize,
    },
}

/// A validated episode: joint positions and actions in memory, frames read on demand.
#[derive(Debug)]
pub struct Episode {
    camera_names: Vec<String>,
    images: Vec<FrameReader>,
    len: usize,
    height: usize,
    width: usize,
    qpos: Vec<f32>,
    action: Vec<f32>,
    /// Width of a qpos / action row (14 on ALOHA).
    dim: usize,
    // Keeps the file open while the datasets live.
    _file: hdf5::File,
}

impl Episode {
    /// Opens an episode with the rig's cameras ([`camera_names`]), validating the whole
    /// layout.
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        Self::open_with_cameras(path, &camera_names())
    }

    /// Opens an episode with the named cameras under `/observations/images` (e.g.
    /// `["cam_top"]` for ALOHA's simulated episodes), in that order.
    pub fn open_with_cameras(path: &Path, cameras: &[&str]) -> Result<Self, ReplayError> {
        if cameras.is_empty() {
            return Err(ReplayError::NoCameras);
        }
        let file = hdf5::File::open(path).map_err(|source| ReplayError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        let compress_flag = compress_attribute(&file);

        let mut images = Vec::with_capacity(cameras.len());
        // T, H, W of the first camera: the others must match it.
        let mut frame_shape: Option<[usize; 3]> = None;
        for name in cameras {
            let dataset = crate::image_dataset(name);
            let ds = open_dataset(&file, &dataset)?;
            let shape = ds.shape();
            if compress_flag || shape.len() == 2 {
                return Err(ReplayError::Compressed { dataset });
            }
            if shape.len() != 4 {
                return Err(ReplayError::WrongRank {
                    dataset,
                    want: 4,
                    got: shape,
                });
            }
            match descriptor(&ds, &dataset)? {
                TypeDescriptor::Unsigned(IntSize::U1) => {}
                other => {
                    return Err(ReplayError::WrongDtype {
                        dataset,
                        want: "uint8",
                        got: other.to_string(),
                    });
                }
            }
            if shape[3] != 3 {
                let want = vec![shape[0], shape[1], shape[2], 3];
                return Err(wrong_shape(dataset, want, shape, "3 colour channels (RGB)"));
            }
            let thw = [shape[0], shape[1], shape[2]];
            match frame_shape {
                None => frame_shape = Some(thw),
                Some(first) if first != thw => {
                    let want = vec![first[0], first[1], first[2], 3];
                    let because = "T, H, W of the first camera";
                    return Err(wrong_shape(dataset, want, shape, because));
                }
                Some(_) => {}
            }
            images.push(ds);
        }
        let Some([len, height, width]) = frame_shape else {
            return Err(ReplayError::NoCameras);
        };
        let images = images
            .into_iter()
            .zip(cameras)
            .map(|(ds, name)| {
                FrameReader::new(ds, len, height, width).map_err(|source| ReplayError::Read {
                    dataset: crate::image_dataset(name),
                    source,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;

        let (qpos, dim) = read_rows(&file, QPOS, len, None)?;
        let (action, _) = read_rows(&file, ACTION, len, Some(dim))?;
        if len == 0 {
            return Err(ReplayError::Empty);
        }
        let episode = Self {
            camera_names: cameras.iter().map(|c| c.to_string()).collect(),
            images,
            len,
            height,
            width,
            qpos,
            action,
            dim,
            _file: file,
        };
        // The header can be intact while frame data is not (a cut-off copy): read the last
        // frame of every camera now rather than fail mid-replay.
        let mut scratch = vec![0u8; height * width * 3];
        for camera in 0..cameras.len() {
            episode.read_frame(camera, len - 1, &mut scratch)?;
        }
        Ok(episode)
    }

    /// Time steps T.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Always false: an empty episode is refused at open.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// The cameras' names, in the episode's order.
    pub fn camera_names(&self) -> &[String] {
        &self.camera_names
    }
    /// Frame size (rows H, columns W), the same for every camera.
    pub fn image_shape(&self) -> (usize, usize) {
        (self.height, self.width)
    }
    /// Width of a qpos or action row (14 on ALOHA).
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Joint positions at step `t`; empty when `t >= len()`.
    pub fn qpos(&self, t: usize) -> &[f32] {
        row(&self.qpos, self.dim, t)
    }
    /// The recorded action at step `t`; empty when `t >= len()`.
    pub fn action(&self, t: usize) -> &[f32] {
        row(&self.action, self.dim, t)
    }

    /// Reads camera `camera`'s frame at step `t` into `out` (H*W*3 bytes, HWC RGB), with no
    /// Rust-side allocation.
    pub fn read_frame(&self, camera: usize, t: usize, out: &mut [u8]) -> Result<(), ReplayError> {
        let reader = self.images.get(camera).ok_or(ReplayError::NoSuchCamera {
            camera,
            cameras: self.images.len(),
        })?;
        if t >= self.len {
            return Err(ReplayError::NoSuchStep { t, len: self.len });
        }
        let want = self.height * self.width * 3;
        if out.len() != want {
            return Err(ReplayError::WrongBuffer {
                want,
                got: out.len(),
            });
        }
        reader.read(t, out).map_err(|source| ReplayError::Read {
            dataset: crate::image_dataset(&self.camera_names[camera]),
            source,
        })?;
        Ok(())
    }
}

fn row(data: &[f32], dim: usize, t: usize) -> &[f32] {
    data.get(t * dim..(t + 1) * dim).unwrap_or(&[])
}

fn wrong_shape(
    dataset: String,
    want: Vec<usize>,
    got: Vec<usize>,
    because: &'static str,
) -> ReplayError {
    ReplayError::WrongShape {
        dataset,
        want,
        got,
        because,
    }
}

/// ALOHA marks JPEG-compressed episodes with a true root attribute `compress`.
fn compress_attribute(file: &hdf5::File) -> bool {
    let Ok(attr) = file.attr("compress") else {
        return false;
    };
    attr.read_scalar::<bool>()
        .or_else(|_| attr.read_scalar::<i64>().map(|v| v != 0))
        .unwrap_or(false)
}

fn open_dataset(file: &hdf5::File, dataset: &str) -> Result<hdf5::Dataset, ReplayError> {
    if !file.link_exists(dataset) {
        return Err(ReplayError::Missing {
            dataset: dataset.to_string(),
        });
    }
    file.dataset(dataset).map_err(|source| ReplayError::Read {
        dataset: dataset.to_string(),
        source,
    })
}

fn descriptor(ds: &hdf5::Dataset, dataset: &str) -> Result<TypeDescriptor, ReplayError> {
    ds.dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|source| ReplayError::Read {
            dataset: dataset.to_string(),
            source,
        })
}

/// Reads a float `[len, D]` dataset as `f32` rows; `dim` fixes D when given.
fn read_rows(
    file: &hdf5::File,
    dataset: &str,
    len: usize,
    dim: Option<usize>,
) -> Result<(Vec<f32>, usize), ReplayError> {
    let ds = open_dataset(file, dataset)?;
    let shape = ds.shape();
    if shape.len() != 2 {
        return Err(ReplayError::WrongRank {
            dataset: dataset.to_string(),
            want: 2,
            got: shape,
        });
    }
    match descriptor(&ds, dataset)? {
        TypeDescriptor::Float(FloatSize::U4 | FloatSize::U8) => {}
        other => {
            return Err(ReplayError::WrongDtype {
                dataset: dataset.to_string(),
                want: "float32 or float64",
                got: other.to_string(),
            });
        }
    }
    let want_dim = dim.unwrap_or(shape[1]);
    if shape[0] != len || shape[1] != want_dim {
        let because = if dim.is_some() {
            "T of the images, width of observations/qpos"
        } else {
            "T of the images"
        };
        return Err(wrong_shape(
            dataset.to_string(),
            vec![len, want_dim],
            shape,
            because,
        ));
    }
    let values = ds.read_raw::<f32>().map_err(|source| ReplayError::Read {
        dataset: dataset.to_string(),
        source,
    })?;
    Ok((values, want_dim))
}

/// One camera's models as a simulator recorded them (`/world/cameras/<cam>`).
#[derive(Debug, Clone, PartialEq)]
pub struct WorldCamera {
    /// The camera's name.
    pub name: String,
    /// Frame rows H of its images.
    pub height: usize,
    /// Frame columns W of its images.
    pub width: usize,
    /// K, row-major (`intrinsics`).
    pub intrinsics: [f64; 9],
    /// The OpenCV camera's pose at every step: position, quaternion wxyz
    /// (`world_from_camera`).
    pub world_from_camera: Vec<[f64; 7]>,
}

/// The camera models and arm bases a simulator recorded with an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldCameras {
    /// Left, right: position, quaternion wxyz (`/world/arm_bases`).
    pub arm_bases: [[f64; 7]; 2],
    /// The cameras asked for, in that order.
    pub cameras: Vec<WorldCamera>,
}

/// The camera models and arm bases recorded with the episode at `path` for the cameras
/// named; `Ok(None)` for an episode without a `/world` group (a real robot's). A `/world`
/// group that is there but incomplete is an error naming what is missing.
pub fn world_cameras(path: &Path, names: &[&str]) -> Result<Option<WorldCameras>, String> {
    let file = hdf5::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if file.group("world").is_err() {
        return Ok(None);
    }
    let read = |name: &str, want: &[usize]| -> Result<Vec<f64>, String> {
        let d = file
            .dataset(name)
            .map_err(|_| format!("/{name} is missing"))?;
        let shape = d.shape();
        if want.iter().zip(&shape).any(|(w, s)| *w != 0 && w != s) || shape.len() != want.len() {
            return Err(format!("/{name} has shape {shape:?}, want {want:?}"));
        }
        d.read_raw::<f64>().map_err(|e| format!("/{name}: {e}"))
    };
    let pose = |p: &[f64]| -> [f64; 7] { std::array::from_fn(|i| p[i]) };
    let bases = read(ARM_BASES, &[2, 7])?;
    let arm_bases = [pose(&bases[..7]), pose(&bases[7..])];
    let mut cameras = Vec::with_capacity(names.len());
    for &name in names {
        let dataset = crate::image_dataset(name);
        let shape = file
            .dataset(&dataset)
            .map_err(|_| format!("/{dataset} is missing"))?
            .shape();
        let (height, width) = match shape[..] {
            [_, h, w, 3] => (h, w),
            _ => return Err(format!("/{dataset} has shape {shape:?}")),
        };
        let group = world_camera(name);
        let k = read(&format!("{group}/intrinsics"), &[3, 3])?;
        let poses = read(&format!("{group}/world_from_camera"), &[0, 7])?;
        cameras.push(WorldCamera {
            name: name.to_owned(),
            height,
            width,
            intrinsics: std::array::from_fn(|i| k[i]),
            world_from_camera: poses.chunks_exact(7).map(pose).collect(),
        });
    }
    Ok(Some(WorldCameras { arm_bases, cameras }))
}
