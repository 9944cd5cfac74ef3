//! PNG plots for midmoe's reports: a small RGB raster with lines, rectangles, discs and a
//! built-in bitmap font, plus a histogram ([`histogram_png`]) and a latency chart
//! ([`latency_chart_png`]: p50 / p99 / max bars over log-ms histograms) and a success-rate
//! chart ([`rate_chart_png`]: bars with interval whiskers).
//!
//! Coordinates are pixels, `x` right and `y` down, and pixel `(i, j)` is centred on the integer
//! point `(i, j)`: a horizontal line at `y = 2` lights row 2 only. Every drawing call clips to the
//! canvas and never panics; a call with a NaN or infinite coordinate draws nothing (there is no
//! sensible place to put it). Files are written to a temporary name and renamed, so a failure
//! leaves no half-written PNG behind.
//!
//! # Why not `plotters`
//! Measured on one histogram program, clean release builds on a shared 2-core machine: this
//! crate (png only) builds in 33 s (11 s CPU) into a 0.66 MB binary; `plotters` with only its
//! bitmap backend, encoder and histogram builds in 95 s (34 s CPU) into 1.49 MB, pulls in
//! `image` 0.24 and a second `png`, and draws text only from a TTF we would have to ship (no
//! system fonts: 343 kB of DejaVu Sans Mono embedded). The 5×7 font here needs neither.
#![warn(missing_docs)]

mod font;
mod histogram;
mod latency;
mod rates;
#[cfg(test)]
mod tests;

pub use histogram::histogram_png;
pub use latency::{LatencyRow, latency_chart_png};
pub use rates::{RateBar, rate_chart_png};

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Everything plotting can fail with.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Writing the file failed.
    #[error("cannot write {}", path.display())]
    Io {
        /// The file (or its temporary sibling).
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
    /// The PNG encoder refused the image.
    #[error("PNG encoding: {0}")]
    Encode(String),
    /// Nothing to draw (no values, no bins, a canvas of zero size).
    #[error("nothing to plot: {0}")]
    Empty(&'static str),
    /// A background image whose size does not match its bytes, or a zero scale.
    #[error(
        "image of {width}×{height} RGB at scale {scale} needs {want} bytes, got {got} (scale must be ≥ 1)"
    )]
    BadImage {
        /// Its width in pixels.
        width: u32,
        /// Its height in pixels.
        height: u32,
        /// The requested integer scale.
        scale: u32,
        /// The bytes `width × height × 3` needs.
        want: usize,
        /// The bytes given.
        got: usize,
    },
    /// A value to plot is NaN or infinite.
    #[error("value {index} is not finite ({value})")]
    NonFinite {
        /// Its index among the values.
        index: usize,
        /// The value.
        value: f64,
    },
}

/// An RGB8 raster, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    /// A `width × height` canvas filled with `background`.
    pub fn new(width: u32, height: u32, background: [u8; 3]) -> Self {
        let pixels = width as usize * height as usize;
        let mut rgb = Vec::with_capacity(pixels * 3);
        for _ in 0..pixels {
            rgb.extend_from_slice(&background);
        }
        Self { width, height, rgb }
    }

    /// A camera frame (uint8 HWC RGB) as the background, scaled by an integer factor (≥1) so
    /// small frames are readable with annotations drawn over them.
    pub fn from_rgb(width: u32, height: u32, rgb: &[u8], scale: u32) -> Result<Self, PlotError> {
        let want = (width as usize)
            .checked_mul(height as usize)
            .and_then(|p| p.checked_mul(3));
        let out_side = |side: u32| side.checked_mul(scale);
        let (Some(want), Some(out_w), Some(out_h)) = (want, out_side(width), out_side(height))
        else {
            return Err(PlotError::BadImage {
                width,
                height,
                scale,
                want: usize::MAX,
                got: rgb.len(),
            });
        };
        if scale == 0 || rgb.len() != want {
            return Err(PlotError::BadImage {
                width,
                height,
                scale,
                want,
                got: rgb.len(),
            });
        }
        let s = scale as usize;
        let mut out = Vec::with_capacity(want * s * s);
        for row in rgb.chunks_exact(width as usize * 3) {
            let mut scaled_row = Vec::with_capacity(row.len() * s);
            for px in row.chunks_exact(3) {
                for _ in 0..s {
                    scaled_row.extend_from_slice(px);
                }
            }
            for _ in 0..s {
                out.extend_from_slice(&scaled_row);
            }
        }
        Ok(Self {
            width: out_w,
            height: out_h,
            rgb: out,
        })
    }

    /// Copies `src` onto this canvas with its top-left corner at `(x, y)`, clipped.
    pub fn paste(&mut self, src: &Canvas, x: u32, y: u32) {
        for row in 0..src.height {
            let ty = y + row;
            if ty >= self.height {
                break;
            }
            let cols = src.width.min(self.width.saturating_sub(x)) as usize;
            let from = row as usize * src.width as usize * 3;
            let to = (ty as usize * self.width as usize + x as usize) * 3;
            self.rgb[to..to + cols * 3].copy_from_slice(&src.rgb[from..from + cols * 3]);
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The raw RGB bytes, row-major.
    #[cfg(test)]
    fn rgb(&self) -> &[u8] {
        &self.rgb
    }

    /// The colour at `(x, y)`, or `None` outside the canvas.
    #[cfg(test)]
    fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }

    fn set(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        self.rgb[i..i + 3].copy_from_slice(&colour);
    }

    /// The pixel index range `[lo, hi]` covering `[a, b]` on an axis of `len` pixels, clipped;
    /// `None` when it misses the canvas.
    fn span(a: f64, b: f64, len: u32) -> Option<(i64, i64)> {
        let lo = a.min(b).ceil().max(0.0);
        let hi = a.max(b).floor().min(f64::from(len) - 1.0);
        (lo <= hi).then_some((lo as i64, hi as i64))
    }

    /// A straight segment with round caps: every pixel whose centre lies within
    /// `max(thickness, 1) / 2` of the segment.
    pub fn line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, colour: [u8; 3], thickness: f32) {
        let [x0, y0, x1, y1] = [x0, y0, x1, y1].map(f64::from);
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return;
        }
        let half = if thickness.is_finite() {
            f64::from(thickness).max(1.0) / 2.0
        } else {
            0.5
        };
        let Some((xa, xb)) = Self::span(x0.min(x1) - half, x0.max(x1) + half, self.width) else {
            return;
        };
        let Some((ya, yb)) = Self::span(y0.min(y1) - half, y0.max(y1) + half, self.height) else {
            return;
        };
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len2 = dx * dx + dy * dy;
        // A tiny tolerance so a pixel exactly `half` away (a thin line between two rows) is
        // drawn on both sides rather than on whichever side rounding favours.
        let limit = half * half + 1e-9;
        for y in ya..=yb {
            for x in xa..=xb {
                let (px, py) = (x as f64 - x0, y as f64 - y0);
                let t = if len2 > 0.0 {
                    ((px * dx + py * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (ex, ey) = (px - t * dx, py - t * dy);
                if ex * ex + ey * ey <= limit {
                    self.set(x, y, colour);
                }
            }
        }
    }

    /// Segments between consecutive points; a non-finite point breaks the line there.
    pub fn polyline(&mut self, points: &[(f32, f32)], colour: [u8; 3], thickness: f32) {
        for pair in points.windows(2) {
            let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
            self.line(x0, y0, x1, y1, colour, thickness);
        }
        if let [(x, y)] = points {
            self.line(*x, *y, *x, *y, colour, thickness);
        }
    }

    /// An axis-aligned rectangle with corners `(x0, y0)` and `(x1, y1)` (in either order):
    /// filled, every pixel whose centre is inside; outlined, its four edges one pixel wide.
    pub fn rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, colour: [u8; 3], filled: bool) {
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return;
        }
        if !filled {
            self.line(x0, y0, x1, y0, colour, 1.0);
            self.line(x1, y0, x1, y1, colour, 1.0);
            self.line(x1, y1, x0, y1, colour, 1.0);
            self.line(x0, y1, x0, y0, colour, 1.0);
            return;
        }
        let [x0, y0, x1, y1] = [x0, y0, x1, y1].map(f64::from);
        let (Some((xa, xb)), Some((ya, yb))) = (
            Self::span(x0, x1, self.width),
            Self::span(y0, y1, self.height),
        ) else {
            return;
        };
        for y in ya..=yb {
            for x in xa..=xb {
                self.set(x, y, colour);
            }
        }
    }

    /// A filled disc: every pixel whose centre is within `max(radius, 0.5)` of `(cx, cy)`, so a
    /// tiny disc still marks its pixel.
    pub fn disc(&mut self, cx: f32, cy: f32, radius: f32, colour: [u8; 3]) {
        if !(cx.is_finite() && cy.is_finite() && radius.is_finite()) {
            return;
        }
        let (cx, cy) = (f64::from(cx), f64::from(cy));
        let r = f64::from(radius).max(0.5);
        let (Some((xa, xb)), Some((ya, yb))) = (
            Self::span(cx - r, cx + r, self.width),
            Self::span(cy - r, cy + r, self.height),
        ) else {
            return;
        };
        for y in ya..=yb {
            for x in xa..=xb {
                let (ex, ey) = (x as f64 - cx, y as f64 - cy);
                if ex * ex + ey * ey <= r * r + 1e-9 {
                    self.set(x, y, colour);
                }
            }
        }
    }

    /// `s` in the built-in 5×7 font with its top-left corner at `(x, y)`, each font pixel a
    /// `scale`×`scale` block (0 is taken as 1). Newlines start a new line below.
    pub fn text(&mut self, x: f32, y: f32, s: &str, colour: [u8; 3], scale: u32) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let scale = i64::from(scale.max(1));
        let (left, mut top) = (x.round() as i64, y.round() as i64);
        let mut pen = left;
        for c in s.chars() {
            if c == '\n' {
                pen = left;
                top += i64::from(font::GLYPH_HEIGHT + 2) * scale;
                continue;
            }
            for (row, bits) in font::glyph(c).iter().enumerate() {
                for col in 0..font::GLYPH_WIDTH {
                    if bits & (1 << (font::GLYPH_WIDTH - 1 - col)) == 0 {
                        continue;
                    }
                    let gx = pen + i64::from(col) * scale;
                    let gy = top + row as i64 * scale;
                    for dy in 0..scale {
                        for dx in 0..scale {
                            self.set(gx + dx, gy + dy, colour);
                        }
                    }
                }
            }
            pen += i64::from(font::ADVANCE) * scale;
        }
    }

    /// Width in pixels of `s` drawn by [`Canvas::text`] at `scale` (its longest line).
    pub fn text_width(s: &str, scale: u32) -> u32 {
        let longest = s.lines().map(|l| l.chars().count()).max().unwrap_or(0) as u32;
        (longest * font::ADVANCE).saturating_sub(1) * scale.max(1)
    }

    /// The canvas as a PNG file, written whole or not at all ([`write_atomic`]).
    pub fn save_png(&self, path: &Path) -> Result<(), PlotError> {
        if self.width == 0 || self.height == 0 {
            return Err(PlotError::Empty("a canvas of zero width or height"));
        }
        let mut bytes = Vec::new();
        let mut encoder = png::Encoder::new(&mut bytes, self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let encode = |e: png::EncodingError| PlotError::Encode(e.to_string());
        let mut writer = encoder.write_header().map_err(encode)?;
        writer.write_image_data(&self.rgb).map_err(encode)?;
        writer.finish().map_err(encode)?;
        write_atomic(path, &bytes)
    }
}

/// A sibling of `path` that no one else writes: `.NAME.tmp-PID`.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "plot.png".to_owned());
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `bytes` to `path` through a temporary sibling and a rename, so a failure leaves
/// nothing half-written (the PNGs, and the JSON reports written next to them).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PlotError> {
    let tmp = temp_path(path);
    let result = (|| {
        let mut f = File::create(&tmp).map_err(|source| PlotError::Io {
            path: tmp.clone(),
            source,
        })?;
        f.write_all(bytes)
            .and_then(|()| f.sync_all())
            .map_err(|source| PlotError::Io {
                path: tmp.clone(),
                source,
            })?;
        std::fs::rename(&tmp, path).map_err(|source| PlotError::Io {
            path: path.to_path_buf(),
            source,
        })
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
