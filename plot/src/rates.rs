//! The success-rate chart: one bar per row (a rate in [0, 1]) with its interval as a
//! whisker, labelled under the bar.

use std::path::Path;

use super::{Canvas, PlotError};

/// One bar of [`rate_chart_png`].
#[derive(Debug, Clone, PartialEq)]
pub struct RateBar {
    /// Under the bar.
    pub label: String,
    /// The rate, in [0, 1].
    pub rate: f64,
    /// Its interval (e.g. 95% Wilson), in [0, 1].
    pub interval: [f64; 2],
}

/// Bars of rates with interval whiskers on a 0–100% axis, titled.
pub fn rate_chart_png(path: &Path, bars: &[RateBar], title: &str) -> Result<(), PlotError> {
    if bars.is_empty() {
        return Err(PlotError::Empty("no rates to chart"));
    }
    for (index, v) in bars
        .iter()
        .flat_map(|b| [b.rate, b.interval[0], b.interval[1]])
        .enumerate()
    {
        if !v.is_finite() {
            return Err(PlotError::NonFinite { index, value: v });
        }
    }
    let slot = 90u32;
    let w = (80 + slot * bars.len() as u32 + 20).max(Canvas::text_width(title, 2) + 20);
    let h = 400u32;
    let (left, top, bottom) = (70.0f32, 40.0f32, 320.0f32);
    let black = [0, 0, 0];
    let mut c = Canvas::new(w, h, [255, 255, 255]);
    c.text(10.0, 10.0, title, black, 2);
    let y = |v: f64| bottom - v.clamp(0.0, 1.0) as f32 * (bottom - top);
    c.line(left, bottom, w as f32 - 10.0, bottom, black, 1.0);
    c.line(left, top, left, bottom, black, 1.0);
    for pct in [0, 25, 50, 75, 100] {
        let yy = y(f64::from(pct) / 100.0);
        c.line(left - 5.0, yy, left, yy, black, 1.0);
        let label = format!("{pct}%");
        let lw = Canvas::text_width(&label, 1) as f32;
        c.text(left - 9.0 - lw, yy - 3.0, &label, black, 1);
    }
    for (i, b) in bars.iter().enumerate() {
        let x0 = left + 15.0 + i as f32 * slot as f32;
        let x1 = x0 + slot as f32 - 30.0;
        c.rect(x0, y(b.rate), x1, bottom, [70, 110, 200], true);
        c.rect(x0, y(b.rate), x1, bottom, [30, 50, 120], false);
        let xm = (x0 + x1) / 2.0;
        let (lo, hi) = (y(b.interval[0]), y(b.interval[1]));
        c.line(xm, lo, xm, hi, black, 1.5);
        c.line(xm - 6.0, lo, xm + 6.0, lo, black, 1.5);
        c.line(xm - 6.0, hi, xm + 6.0, hi, black, 1.5);
        let value = format!("{:.0}%", 100.0 * b.rate);
        c.text(
            xm - Canvas::text_width(&value, 1) as f32 / 2.0,
            hi - 12.0,
            &value,
            black,
            1,
        );
        for (k, part) in b.label.split_whitespace().enumerate() {
            let lw = Canvas::text_width(part, 1) as f32;
            c.text(
                xm - lw / 2.0,
                bottom + 8.0 + 10.0 * k as f32,
                part,
                black,
                1,
            );
        }
    }
    c.save_png(path)
}
