//! The histogram plot: equal-width bins, bars, labelled axes.

use std::path::Path;

use super::{Canvas, PlotError};

/// Counts of `values` in `bins` equal-width bins over `[lo, hi]`; the last bin is closed so
/// `hi` itself is counted.
pub(crate) fn bin_counts(values: &[f64], bins: usize, lo: f64, hi: f64) -> Vec<u64> {
    let mut counts = vec![0u64; bins];
    let width = (hi - lo) / bins as f64;
    for &v in values {
        let i = if width > 0.0 {
            (((v - lo) / width).floor().max(0.0) as usize).min(bins - 1)
        } else {
            0
        };
        counts[i] += 1;
    }
    counts
}

/// A short label for an axis tick: fixed point for ordinary magnitudes, scientific otherwise.
pub(crate) fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".to_owned()
    } else if (1e-3..1e5).contains(&a) {
        let s = format!("{v:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_owned()
    } else {
        format!("{v:.2e}")
    }
}

/// A titled histogram with labelled axes (counts vs value), `bins` equal-width bins over
/// [min, max] of `values`. A single repeated value gets a bin of width 1 centred on it.
pub fn histogram_png(
    path: &Path,
    values: &[f64],
    bins: usize,
    title: &str,
    x_label: &str,
) -> Result<(), PlotError> {
    if values.is_empty() {
        return Err(PlotError::Empty("no values for the histogram"));
    }
    if bins == 0 {
        return Err(PlotError::Empty("a histogram needs at least one bin"));
    }
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(PlotError::NonFinite { index, value });
    }
    let (mut lo, mut hi) = values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if hi <= lo {
        lo -= 0.5;
        hi += 0.5;
    }
    let counts = bin_counts(values, bins, lo, hi);
    let top_count = counts.iter().copied().max().unwrap_or(0).max(1);

    const W: u32 = 640;
    const H: u32 = 400;
    let (left, right, top, bottom) = (70.0f32, 620.0f32, 40.0f32, 340.0f32);
    let black = [0, 0, 0];
    let mut c = Canvas::new(W, H, [255, 255, 255]);
    let title_x = (W as f32 - Canvas::text_width(title, 2) as f32) / 2.0;
    c.text(title_x.max(2.0), 10.0, title, black, 2);

    let bin_w = (right - left) / bins as f32;
    for (i, &n) in counts.iter().enumerate() {
        if n == 0 {
            continue;
        }
        let x0 = left + i as f32 * bin_w;
        let y0 = bottom - (n as f32 / top_count as f32) * (bottom - top);
        c.rect(x0 + 1.0, y0, x0 + bin_w - 1.0, bottom, [70, 110, 200], true);
        c.rect(x0 + 1.0, y0, x0 + bin_w - 1.0, bottom, [30, 50, 120], false);
    }
    c.line(left, bottom, right, bottom, black, 1.0);
    c.line(left, top, left, bottom, black, 1.0);
    for (frac, v) in [(0.0f32, lo), (0.5, (lo + hi) / 2.0), (1.0, hi)] {
        let x = left + frac * (right - left);
        c.line(x, bottom, x, bottom + 5.0, black, 1.0);
        let label = tick_label(v);
        let lw = Canvas::text_width(&label, 1) as f32;
        c.text(x - lw / 2.0, bottom + 9.0, &label, black, 1);
    }
    for (frac, n) in [(0.0f32, 0), (0.5, top_count / 2), (1.0, top_count)] {
        let y = bottom - frac * (bottom - top);
        c.line(left - 5.0, y, left, y, black, 1.0);
        let label = n.to_string();
        let lw = Canvas::text_width(&label, 1) as f32;
        c.text(left - 9.0 - lw, y - 3.0, &label, black, 1);
    }
    c.text(4.0, top - 14.0, "count", black, 1);
    let xl_w = Canvas::text_width(x_label, 1) as f32;
    c.text(
        (left + right - xl_w) / 2.0,
        bottom + 26.0,
        x_label,
        black,
        1,
    );
    let footer = format!("n = {}   bins = {bins}", values.len());
    c.text(left, H as f32 - 16.0, &footer, [90, 90, 90], 1);
    c.save_png(path)
}
