//! Observation sources: the cameras the policy sees. A [`Camera`] fills a caller's buffer
//! with the frame for an instant on the injected clock, so a simulation on
//! [`SimClock`](crate::clock::SimClock) sees the same frames every run.
//!
//! - [`synthetic`]: deterministic moving shapes, a pure function of (seed, camera, time).
//! - `replay` (cargo feature `hdf5`): the frames of a recorded episode (`midmoe-episode`
//!   reads the ALOHA HDF5 layout).
//! - [`world`]: the simulated world's rendered cameras, over its socket.

#[cfg(feature = "hdf5")]
pub mod replay;
pub mod synthetic;
pub mod world;

#[cfg(feature = "hdf5")]
pub use replay::{Episode, ReplayCamera, ReplayError};
pub use synthetic::{SyntheticCamera, aloha_synthetic_cameras};

/// ALOHA's camera frame size (rows, columns).
pub const ALOHA_HEIGHT: usize = 480;
/// ALOHA's camera frame width, columns (see [`ALOHA_HEIGHT`]).
pub const ALOHA_WIDTH: usize = 640;

/// Where a run's cameras come from (`--camera`): one option for every kind of source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraSource {
    /// [`synthetic`] moving shapes.
    Synthetic,
    /// A recorded ALOHA HDF5 episode (`replay:FILE`; cargo feature `hdf5`).
    Replay(std::path::PathBuf),
    /// The simulated world's rendered cameras (`world:SOCKET`, what `midmoe world` prints).
    World(std::path::PathBuf),
}

/// A camera source that is none of `synthetic`, `replay:FILE`, `world:SOCKET`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("camera {0:?}: expected synthetic, replay:FILE or world:SOCKET")]
pub struct BadCameraSource(pub String);

impl std::str::FromStr for CameraSource {
    type Err = BadCameraSource;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let path = |p: &str| {
            if p.is_empty() {
                Err(BadCameraSource(s.to_owned()))
            } else {
                Ok(std::path::PathBuf::from(p))
            }
        };
        if s == "synthetic" {
            Ok(Self::Synthetic)
        } else if let Some(p) = s.strip_prefix("replay:") {
            path(p).map(Self::Replay)
        } else if let Some(p) = s.strip_prefix("world:") {
            path(p).map(Self::World)
        } else {
            Err(BadCameraSource(s.to_owned()))
        }
    }
}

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
    #[error("camera I/O")]
    Io(#[from] std::io::Error),
    /// Reading a recorded episode failed.
    #[cfg(feature = "hdf5")]
    #[error(transparent)]
    Replay(#[from] ReplayError),
}

/// A source of RGB frames (HWC, 8 bits a channel).
pub trait Camera: Send {
    /// The camera's name, e.g. "cam_high" (one of the rig's, `midmoe_rig::Rig::camera_names`).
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

/// A camera size that is not `HEIGHTxWIDTH` with each side from 8 to 4096 pixels.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("camera size {0:?}: expected HEIGHTxWIDTH, e.g. 480x640, each side 8 to 4096")]
pub struct BadCameraSize(pub String);

/// Parses a camera size `HEIGHTxWIDTH`, e.g. `480x640`, into (height, width).
pub fn parse_camera_size(s: &str) -> Result<(usize, usize), BadCameraSize> {
    let bad = || BadCameraSize(s.to_owned());
    let (h, w) = s.split_once('x').ok_or_else(bad)?;
    let (h, w) = (
        h.parse::<usize>().map_err(|_| bad())?,
        w.parse::<usize>().map_err(|_| bad())?,
    );
    if !(8..=4096).contains(&h) || !(8..=4096).contains(&w) {
        return Err(bad());
    }
    Ok((h, w))
}

#[cfg(test)]
mod size_tests {
    use super::*;

    #[test]
    fn camera_sources_parse_or_are_refused_by_name() {
        assert_eq!("synthetic".parse(), Ok(CameraSource::Synthetic));
        assert_eq!(
            "replay:a.hdf5".parse(),
            Ok(CameraSource::Replay("a.hdf5".into()))
        );
        assert_eq!(
            "world:/tmp/w.sock".parse(),
            Ok(CameraSource::World("/tmp/w.sock".into()))
        );
        for bad in ["", "replay:", "world:", "usb:0"] {
            let e = bad.parse::<CameraSource>().unwrap_err();
            assert!(e.to_string().contains(&format!("{bad:?}")), "{e}");
        }
    }

    #[test]
    fn camera_sizes_parse_or_are_refused() {
        assert_eq!(parse_camera_size("48x64"), Ok((48, 64)));
        assert_eq!(parse_camera_size("4096x8"), Ok((4096, 8)));
        for bad in ["48", "4x64", "64x4097", "axb", "x", ""] {
            let e = parse_camera_size(bad).unwrap_err();
            assert!(e.to_string().contains(&format!("{bad:?}")), "{e}");
        }
    }
}
