//! Synthetic cameras: a few coloured rectangles and discs moving on smooth periodic paths
//! over a grey gradient. A frame is a pure function of (seed, camera index, time): the path
//! phase is taken from the time with integer arithmetic and the sine is a fixed polynomial
//! (only `+`, `*`), so frames are bit-identical across runs and machines.
//!
//! The background is grey (r = g = b) and every shape colour is saturated, so a test (or a
//! viewer) can tell shapes from background by colour alone.

use super::{Camera, CameraError, FrameMeta, check_buffer};

/// Shapes a synthetic camera draws, in drawing order (a later shape covers an earlier one).
pub const SHAPE_COUNT: usize = 3;

/// Saturated colours, none grey, so shapes never look like background.
const PALETTE: [[u8; 3]; 8] = [
    [220, 40, 40],
    [40, 200, 60],
    [50, 80, 230],
    [235, 210, 40],
    [210, 50, 200],
    [40, 210, 210],
    [245, 130, 30],
    [130, 60, 230],
];

/// The outline of a synthetic shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShapeKind {
    /// Axis-aligned rectangle: rows `centre_y ± half_height`, columns `centre_x ± half_width`.
    Rect,
    /// Disc: pixels with `dy² + dx² ≤ half_width²` (`half_height == half_width`).
    Disc,
}

/// Where one shape is at an instant (pixel coordinates, inclusive extents).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    /// Rectangle or disc.
    pub kind: ShapeKind,
    /// Its RGB fill.
    pub colour: [u8; 3],
    /// Centre row, pixels.
    pub centre_y: usize,
    /// Centre column, pixels.
    pub centre_x: usize,
    /// Rows from the centre to the edge.
    pub half_height: usize,
    /// Columns from the centre to the edge.
    pub half_width: usize,
}

/// One shape's fixed motion: a Lissajous path with its own period on each axis.
#[derive(Debug, Clone, Copy)]
struct Motion {
    kind: ShapeKind,
    colour: [u8; 3],
    half_height: usize,
    half_width: usize,
    period_x_ns: u64,
    period_y_ns: u64,
    offset_x_ns: u64,
    offset_y_ns: u64,
}

/// A deterministic moving-shapes camera.
#[derive(Debug, Clone)]
pub struct SyntheticCamera {
    name: String,
    height: usize,
    width: usize,
    /// The gradient, rendered once at construction; a capture copies it, then draws shapes.
    background: Vec<u8>,
    motions: [Motion; SHAPE_COUNT],
    captures: u64,
}

impl SyntheticCamera {
    /// A `height`×`width` camera. `index` and `seed` pick the gradient, shape colours, sizes
    /// and paths: different cameras (or seeds) see different scenes.
    pub fn new(
        name: impl Into<String>,
        index: usize,
        height: usize,
        width: usize,
        seed: u64,
    ) -> Self {
        let mut rng = SplitMix64(seed ^ (index as u64).wrapping_mul(0xA076_1D64_78BD_642F));
        let background = gradient(height, width, &mut rng);
        let first_colour = rng.below(PALETTE.len() as u64) as usize;
        let short_side = height.min(width);
        let motions = std::array::from_fn(|k| {
            let kind = if k == 1 {
                ShapeKind::Disc
            } else {
                ShapeKind::Rect
            };
            // 6–14 % of the short side: visible at 48×64, not covering the scene at 480×640.
            let mut half = || short_side * (6 + rng.below(9) as usize) / 100;
            let (half_height, half_width) = match kind {
                ShapeKind::Rect => (half(), half()),
                ShapeKind::Disc => {
                    let r = half();
                    (r, r)
                }
            };
            let period_x_ns = 1_500_000_000 + rng.below(3_000_000_000);
            // A y period 1–2× the x one: the paths are Lissajous curves, not lines.
            let period_y_ns = period_x_ns + rng.below(period_x_ns);
            Motion {
                kind,
                // Steps of 3 through 8 colours: the three shapes never share a colour.
                colour: PALETTE[(first_colour + 3 * k) % PALETTE.len()],
                half_height: half_height.max(1),
                half_width: half_width.max(1),
                period_x_ns,
                period_y_ns,
                offset_x_ns: rng.below(period_x_ns),
                offset_y_ns: rng.below(period_y_ns),
            }
        });
        Self {
            name: name.into(),
            height,
            width,
            background,
            motions,
            captures: 0,
        }
    }

    /// The shapes as drawn at `now_ns`, in drawing order.
    pub fn shapes_at(&self, now_ns: u64) -> [Shape; SHAPE_COUNT] {
        self.motions.map(|m| {
            // Keep the whole shape inside the frame (when it fits at all).
            let span_x = self.width.saturating_sub(1 + 2 * m.half_width);
            let span_y = self.height.saturating_sub(1 + 2 * m.half_height);
            Shape {
                kind: m.kind,
                colour: m.colour,
                centre_x: m.half_width + along(span_x, now_ns, m.offset_x_ns, m.period_x_ns),
                centre_y: m.half_height + along(span_y, now_ns, m.offset_y_ns, m.period_y_ns),
                half_height: m.half_height,
                half_width: m.half_width,
            }
        })
    }

    fn draw(&self, shape: &Shape, out: &mut [u8]) {
        let (w, h) = (self.width, self.height);
        let mut fill_row = |y: usize, x0: usize, x1: usize| {
            if y >= h || w == 0 {
                return;
            }
            let x1 = x1.min(w.saturating_sub(1));
            if x0 > x1 {
                return;
            }
            let row = &mut out[(y * w + x0) * 3..(y * w + x1 + 1) * 3];
            for px in row.chunks_exact_mut(3) {
                px.copy_from_slice(&shape.colour);
            }
        };
        let (cy, cx) = (shape.centre_y, shape.centre_x);
        match shape.kind {
            ShapeKind::Rect => {
                for y in cy.saturating_sub(shape.half_height)..=cy + shape.half_height {
                    fill_row(
                        y,
                        cx.saturating_sub(shape.half_width),
                        cx + shape.half_width,
                    );
                }
            }
            ShapeKind::Disc => {
                let r = shape.half_width as u64;
                for dy in 0..=r {
                    // Integer square root: the disc is exactly symmetric about its centre.
                    let half = (r * r - dy * dy).isqrt() as usize;
                    let (x0, x1) = (cx.saturating_sub(half), cx + half);
                    fill_row(cy + dy as usize, x0, x1);
                    if dy > 0 && cy >= dy as usize {
                        fill_row(cy - dy as usize, x0, x1);
                    }
                }
            }
        }
    }
}

impl Camera for SyntheticCamera {
    fn name(&self) -> &str {
        &self.name
    }
    fn height(&self) -> usize {
        self.height
    }
    fn width(&self) -> usize {
        self.width
    }
    fn capture(&mut self, now_ns: u64, out: &mut [u8]) -> Result<FrameMeta, CameraError> {
        check_buffer(self.background.len(), out)?;
        out.copy_from_slice(&self.background);
        for shape in &self.shapes_at(now_ns) {
            self.draw(shape, out);
        }
        let seq = self.captures;
        self.captures += 1;
        Ok(FrameMeta {
            seq,
            time_ns: now_ns,
        })
    }
}

/// The `aloha-sim` rig's cameras (cam_high, cam_low, cam_left_wrist, cam_right_wrist), in
/// its order, indices 0–3.
pub fn aloha_synthetic_cameras(height: usize, width: usize, seed: u64) -> Vec<SyntheticCamera> {
    midmoe_rig::Rig::aloha_sim()
        .camera_names()
        .iter()
        .enumerate()
        .map(|(index, name)| SyntheticCamera::new(*name, index, height, width, seed))
        .collect()
}

/// A grey linear gradient in a seed-chosen direction, values within 40..=185.
fn gradient(height: usize, width: usize, rng: &mut SplitMix64) -> Vec<u8> {
    let gy = rng.below(71) as i64 - 35;
    let gx = rng.below(71) as i64 - 35;
    let base = 110 + rng.below(6) as i64;
    let mut frame = vec![0u8; height * width * 3];
    if width == 0 {
        return frame;
    }
    for (i, px) in frame.chunks_exact_mut(3).enumerate() {
        let (y, x) = ((i / width) as i64, (i % width) as i64);
        let v = base + gy * y / height.max(1) as i64 + gx * x / width as i64;
        px.fill(v.clamp(0, 255) as u8);
    }
    frame
}

/// `span * (1 + sin(2π phase)) / 2`, rounded, where phase = ((now + offset) mod period) / period.
fn along(span: usize, now_ns: u64, offset_ns: u64, period_ns: u64) -> usize {
    let phase_ns = (now_ns % period_ns + offset_ns) % period_ns;
    let unit = 0.5 + 0.5 * sin_turns(phase_ns as f64 / period_ns as f64);
    (unit * span as f64 + 0.5) as usize
}

/// sin(2π·p) for p in [0, 1): folded to [-π/2, π/2], then Taylor to x⁹ (error < 4e-6).
/// Deliberately not `f64::sin`, whose last bit may differ between libm versions.
fn sin_turns(p: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    let mut x = 2.0 * PI * p;
    if x > PI {
        x -= 2.0 * PI;
    }
    if x > FRAC_PI_2 {
        x = PI - x;
    } else if x < -FRAC_PI_2 {
        x = -PI - x;
    }
    let x2 = x * x;
    x * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0))))
}

/// SplitMix64: tiny, good enough to spread a seed over scene parameters.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform-ish in `0..n` (`n > 0`; modulo bias is irrelevant here).
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sin_polynomial_matches_libm() {
        for i in 0..1000 {
            let p = f64::from(i) / 1000.0;
            let want = (2.0 * std::f64::consts::PI * p).sin();
            assert!(
                (sin_turns(p) - want).abs() < 1e-5,
                "p={p}: {} vs {want}",
                sin_turns(p)
            );
        }
    }

    #[test]
    fn paths_stay_in_the_span_and_cover_it() {
        let (mut lo, mut hi) = (usize::MAX, 0);
        for t in (0..2_000_000_000u64).step_by(1_000_000) {
            let v = along(100, t, 123, 2_000_000_000);
            lo = lo.min(v);
            hi = hi.max(v);
        }
        assert_eq!((lo, hi), (0, 100));
    }

    #[test]
    fn tiny_and_empty_frames_do_not_panic() {
        for (h, w) in [(0, 0), (0, 5), (5, 0), (1, 1), (2, 3)] {
            let mut cam = SyntheticCamera::new("tiny", 0, h, w, 7);
            let mut out = vec![0u8; h * w * 3];
            cam.capture(1_000, &mut out).unwrap();
        }
    }
}
