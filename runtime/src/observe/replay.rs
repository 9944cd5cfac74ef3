//! Replay of a recorded episode in the ALOHA HDF5 layout (cargo feature `hdf5`):
//!
//! ```text
//! /observations/images/<camera>  uint8   [T, H, W, 3]   (one per camera, all the same H, W)
//! /observations/qpos             float64 or float32 [T, D]
//! /action                        float64 or float32 [T, D]   (same D as qpos)
//! ```
//!
//! `/observations/qvel` and `/observations/effort` may be present and are ignored. Episodes
//! saved with ALOHA's `compress=True` (JPEG frames stored 1-D per time step, root attribute
//! `compress`) are refused with [`ReplayError::Compressed`]; decode them first.
//!
//! `qpos` and `action` are read into memory (as `f32`) at open; frames are read one at a time
//! with a hyperslab selection straight into the caller's buffer (no Rust allocation; see
//! `frame_reader` for what libhdf5 itself does). Each read takes the global HDF5 lock, so
//! cameras replaying on several threads take turns; [`ReplayCamera`] reads only when the
//! frame index changes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use hdf5::types::{FloatSize, IntSize, TypeDescriptor};

use super::frame_reader::FrameReader;
use super::{ALOHA_CAMERA_NAMES, Camera, CameraError, FrameMeta, check_buffer};

/// ALOHA records at 50 Hz.
pub const ALOHA_FRAME_PERIOD_NS: u64 = 20_000_000;

const QPOS: &str = "observations/qpos";
const ACTION: &str = "action";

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
    /// Opens an episode with the four ALOHA cameras, validating the whole layout.
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        Self::open_with_cameras(path, &ALOHA_CAMERA_NAMES)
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
            let dataset = format!("observations/images/{name}");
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
                    dataset: format!("observations/images/{name}"),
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
            dataset: format!("observations/images/{}", self.camera_names[camera]),
            source,
        })?;
        Ok(())
    }
}

/// A camera replaying one of an episode's cameras: the frame for `now_ns` is step
/// `(now_ns - start_ns) / period_ns` (step 0 before the start), holding the last frame
/// once the episode has run out.
#[derive(Debug)]
pub struct ReplayCamera {
    episode: Arc<Episode>,
    camera: usize,
    start_ns: u64,
    period_ns: u64,
    /// The frame last read, and its step: repeated captures within a step copy it.
    cached: Vec<u8>,
    cached_step: Option<usize>,
    ended: bool,
}

impl ReplayCamera {
    /// Replays camera `camera` of `episode` at ALOHA's 50 Hz, step 0 at `start_ns`.
    pub fn new(episode: Arc<Episode>, camera: usize, start_ns: u64) -> Result<Self, ReplayError> {
        let cameras = episode.camera_names().len();
        if camera >= cameras {
            return Err(ReplayError::NoSuchCamera { camera, cameras });
        }
        let (h, w) = episode.image_shape();
        Ok(Self {
            episode,
            camera,
            start_ns,
            period_ns: ALOHA_FRAME_PERIOD_NS,
            cached: vec![0; h * w * 3],
            cached_step: None,
            ended: false,
        })
    }

    /// One camera per episode camera, all starting at `start_ns`.
    pub fn all(episode: &Arc<Episode>, start_ns: u64) -> Vec<Self> {
        (0..episode.camera_names().len())
            .filter_map(|c| Self::new(Arc::clone(episode), c, start_ns).ok())
            .collect()
    }

    /// A different frame period (`period_ns` 0 is taken as 1 ns).
    pub fn with_period_ns(mut self, period_ns: u64) -> Self {
        self.period_ns = period_ns.max(1);
        self
    }

    /// The episode step shown at `now_ns` (clamped to the last step).
    pub fn step_at(&self, now_ns: u64) -> usize {
        let step = now_ns.saturating_sub(self.start_ns) / self.period_ns;
        usize::try_from(step)
            .unwrap_or(usize::MAX)
            .min(self.episode.len() - 1)
    }

    /// True once a capture asked for a time past the episode's last step.
    pub fn ended(&self) -> bool {
        self.ended
    }

    /// The episode this camera reads.
    pub fn episode(&self) -> &Arc<Episode> {
        &self.episode
    }
}

impl Camera for ReplayCamera {
    fn name(&self) -> &str {
        &self.episode.camera_names()[self.camera]
    }
    fn height(&self) -> usize {
        self.episode.image_shape().0
    }
    fn width(&self) -> usize {
        self.episode.image_shape().1
    }
    fn capture(&mut self, now_ns: u64, out: &mut [u8]) -> Result<FrameMeta, CameraError> {
        check_buffer(self.cached.len(), out)?;
        let raw_step = now_ns.saturating_sub(self.start_ns) / self.period_ns;
        let step = self.step_at(now_ns);
        if raw_step > step as u64 {
            self.ended = true;
        }
        if self.cached_step != Some(step) {
            self.episode
                .read_frame(self.camera, step, &mut self.cached)?;
            self.cached_step = Some(step);
        }
        out.copy_from_slice(&self.cached);
        Ok(FrameMeta {
            seq: step as u64,
            time_ns: now_ns,
        })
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
