//! Replay of a recorded episode (cargo feature `hdf5`): [`ReplayCamera`] plays one camera of
//! a [`midmoe_episode::Episode`] (the one reader of the layout, `midmoe-episode`) on the
//! injected clock, reading only when the frame index changes.

use std::sync::Arc;

pub use midmoe_episode::FRAME_PERIOD_NS as ALOHA_FRAME_PERIOD_NS;
pub use midmoe_episode::{Episode, ReplayError};

use super::{Camera, CameraError, FrameMeta, check_buffer};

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
