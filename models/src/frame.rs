//! [`Frame`]: one camera frame as every model takes it (uint8 RGB, row-major HWC) — its own
//! module so that the int8 calibration, the per-module commands and the policy all name it
//! without one importing another.

/// One camera frame: `height × width × 3` RGB bytes, row-major (HWC).
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// `height · width · 3` bytes, R, G, B per pixel.
    pub data: &'a [u8],
    /// Rows, pixels.
    pub height: usize,
    /// Columns, pixels.
    pub width: usize,
}

/// One frame per camera, each owning its bytes `(RGB, height, width)`: what a capture or a
/// `.npy` file gives before the models borrow it as [`Frame`]s.
pub type FrameSet = Vec<(Vec<u8>, usize, usize)>;

/// The frames of a set, as the models take them.
pub fn frame_views(set: &[(Vec<u8>, usize, usize)]) -> Vec<Frame<'_>> {
    set.iter()
        .map(|(data, height, width)| Frame {
            data,
            height: *height,
            width: *width,
        })
        .collect()
}
