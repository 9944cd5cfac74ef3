//! Observation sources: the cameras the policy sees. A [`Camera`] fills a caller's buffer
//! with the frame for an instant on the injected clock, so a simulation on
//! [`SimClock`](crate::clock::SimClock) sees the same frames every run.
//!
//! - [`synthetic`]: deterministic moving shapes, a pure function of (seed, camera, time).
//! - `replay` (cargo feature `hdf5`): frames, joint positions and actions of a recorded
//!   episode in the ALOHA HDF5 layout.

#[cfg(feature = "hdf5")]
mod frame_reader;
#[cfg(feature = "hdf5")]
pub mod replay;
pub mod synthetic;

#[cfg(feature = "hdf5")]
pub use replay::{Episode, ReplayCamera, ReplayError};
pub use synthetic::{SyntheticCamera, aloha_synthetic_cameras};

/// The four ALOHA cameras, in the order the policy takes them.
pub const ALOHA_CAMERA_NAMES: [&str; 4] =
    ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"];
/// ALOHA's camera frame size (rows, columns).
pub const ALOHA_HEIGHT: usize = 480;
/// ALOHA's camera frame width, columns (see [`ALOHA_HEIGHT`]).
pub const ALOHA_WIDTH: usize = 640;

/// What a capture produced, besides the pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameMeta {
    /// Which frame of this camera: two captures with equal `seq` hold the same image.
    /// Synthetic cameras count captures; replay cameras give the episode's frame index.
    pub seq: u64,
    /// Capture time on the injected clock (the `now_ns` the frame was asked for).
    pub time_ns: u64,
}

/// Why a capture produced no frame.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    /// `out` must hold exactly `height * width * 3` bytes.
    #[error("frame buffer holds {got} bytes, the camera writes {want} (height*width*3)")]
    WrongBuffer {
        /// Bytes one frame takes.
        want: usize,
        /// Bytes the buffer holds.
        got: usize,
    },
    /// The source has no more frames (a live stream that closed).
    #[error("the camera has no more frames")]
    Ended,
    /// Reading the source failed.
    #[error("camera I/O: {0}")]
    Io(#[from] std::io::Error),
    /// Reading a recorded episode failed.
    #[cfg(feature = "hdf5")]
    #[error(transparent)]
    Replay(#[from] ReplayError),
}

/// A source of RGB frames (HWC, 8 bits a channel).
pub trait Camera: Send {
    /// The camera's name, e.g. "cam_high" (one of [`ALOHA_CAMERA_NAMES`] for ALOHA).
    fn name(&self) -> &str;
    /// Rows of a frame.
    fn height(&self) -> usize;
    /// Columns of a frame.
    fn width(&self) -> usize;
    /// Bytes one frame takes: `height * width * 3`.
    fn frame_len(&self) -> usize {
        self.height() * self.width() * 3
    }
    /// Fills `out` (`height * width * 3` RGB bytes, HWC) with the frame for `now_ns`.
    /// A wrong `out` length is [`CameraError::WrongBuffer`], never a panic.
    fn capture(&mut self, now_ns: u64, out: &mut [u8]) -> Result<FrameMeta, CameraError>;
}

/// The length check every camera does first.
pub(crate) fn check_buffer(want: usize, out: &[u8]) -> Result<(), CameraError> {
    if out.len() == want {
        Ok(())
    } else {
        Err(CameraError::WrongBuffer {
            want,
            got: out.len(),
        })
    }
}
