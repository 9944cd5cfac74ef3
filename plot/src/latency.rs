//! The latency chart of `midmoe bench`: one row per timed component on a log-scale ms axis
//! (components span microseconds to hundreds of milliseconds), a bar each for p50 / p99 / max
//! and, where the samples were kept, the component's latency histogram behind them.

use std::path::Path;

use super::{Canvas, PlotError};

/// One timed component of a [`latency_chart_png`], in ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyRow<'a> {
    /// The row's label.
    pub name: &'a str,
    /// Median latency.
    pub p50_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest latency.
    pub max_ms: f64,
    /// Every sample, when the source kept them: drawn as the row's histogram (empty: none).
    pub samples_ms: &'a [f64],
}

const BACKGROUND: [u8; 3] = [255, 255, 255];
const INK: [u8; 3] = [30, 30, 30];
const GRID: [u8; 3] = [210, 210, 210];
/// The histogram columns behind a row's bars.
const HISTOGRAM: [u8; 3] = [150, 190, 150];
/// Histogram bins over the plot's width (log-spaced, like the axis).
const HISTOGRAM_BINS: usize = 80;
/// p50, p99, max.
const BAR_COLOURS: [[u8; 3]; 3] = [[40, 90, 200], [240, 150, 30], [200, 40, 40]];
const BAR_NAMES: [&str; 3] = ["p50", "p99", "max"];
/// Font scale 2: 12 px a character, 14 px tall.
const CHAR_W: f32 = 12.0;
const ROW_H: f32 = 30.0;
/// The histogram band under a row's bars.
const HIST_H: f32 = 24.0;
const BAR_H: f32 = 7.0;
const PLOT_W: f32 = 640.0;
const TOP: f32 = 70.0;

/// The decades the axis spans: from the one at or below the smallest positive figure to the
/// one at or above the largest (one decade when every figure is equal).
fn decades(rows: &[LatencyRow<'_>]) -> Option<(i32, i32)> {
    let values = rows
        .iter()
        .flat_map(|c| [c.p50_ms, c.p99_ms, c.max_ms])
        .filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = values.fold(None, |acc: Option<(f64, f64)>, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })?;
    let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    Some((a, b.max(a + 1)))
}

/// Where `ms` falls on the axis, in pixels from its left end (`None`: not drawable).
fn x_of(ms: f64, (a, b): (i32, i32)) -> Option<f32> {
    (ms.is_finite() && ms > 0.0)
        .then(|| ((ms.log10() - f64::from(a)) / f64::from(b - a) * f64::from(PLOT_W)) as f32)
}

/// The decade's label: 0.001 … 1000.
fn decade_label(k: i32) -> String {
    if k >= 0 {
        format!("{}", 10f64.powi(k))
    } else {
        format!("{:.*}", (-k) as usize, 10f64.powi(k))
    }
}

/// Counts of `samples` in [`HISTOGRAM_BINS`] log-spaced bins over the axis (values off the
/// axis or not positive and finite are left out).
fn log_histogram(samples: &[f64], axis: (i32, i32)) -> Vec<u64> {
    let mut counts = vec![0u64; HISTOGRAM_BINS];
    for &v in samples {
        if let Some(x) = x_of(v, axis)
            && (0.0..=PLOT_W).contains(&x)
        {
            let b = ((x / PLOT_W) * HISTOGRAM_BINS as f32) as usize;
            counts[b.min(HISTOGRAM_BINS - 1)] += 1;
        }
    }
    counts
}

/// A titled horizontal chart written to `path` as a PNG ([`Canvas::save_png`]): one row per
/// component, a bar each for p50 (blue), p99 (orange) and max (red) on a log-scale ms axis
/// spanning whole decades, over the component's latency histogram (green, log-spaced bins)
/// when it has samples. Figures that are not positive and finite are not drawn.
pub fn latency_chart_png(
    path: &Path,
    title: &str,
    rows: &[LatencyRow<'_>],
) -> Result<(), PlotError> {
    let axis = decades(rows).ok_or(PlotError::Empty("no positive latency to draw"))?;
    let longest = rows
        .iter()
        .map(|c| Canvas::text_width(c.name, 2))
        .max()
        .unwrap_or(0) as f32;
    let left = 16.0 + longest + 16.0;
    let width = (left + PLOT_W + 40.0) as u32;
    // With histograms each row gets a band of its own under the bars.
    let histograms = rows.iter().any(|r| !r.samples_ms.is_empty());
    let row_h = if histograms { ROW_H + HIST_H } else { ROW_H };
    let height = (TOP + row_h * rows.len() as f32 + 60.0) as u32;
    let mut c = Canvas::new(width, height, BACKGROUND);
    c.text(16.0, 12.0, title, INK, 2);
    for (i, (name, colour)) in BAR_NAMES.iter().zip(BAR_COLOURS).enumerate() {
        let x = left + 110.0 * i as f32;
        c.rect(x, 40.0, x + 14.0, 54.0, colour, true);
        c.text(x + 20.0, 40.0, name, INK, 2);
    }
    if histograms {
        let x = left + 330.0;
        c.rect(x, 40.0, x + 14.0, 54.0, HISTOGRAM, true);
        c.text(x + 20.0, 40.0, "histogram", INK, 2);
    }
    let bottom = TOP + row_h * rows.len() as f32;
    for k in axis.0..=axis.1 {
        let x = left + x_of(10f64.powi(k), axis).unwrap_or(0.0);
        c.line(x, TOP - 4.0, x, bottom, GRID, 1.0);
        let label = decade_label(k);
        c.text(
            x - CHAR_W * label.len() as f32 / 2.0,
            bottom + 6.0,
            &label,
            INK,
            2,
        );
    }
    c.text(
        left + PLOT_W / 2.0 - 80.0,
        bottom + 28.0,
        "ms (log scale)",
        INK,
        2,
    );
    for (i, row) in rows.iter().enumerate() {
        let y = TOP + row_h * i as f32;
        c.text(16.0, y + 8.0, row.name, INK, 2);
        let counts = log_histogram(row.samples_ms, axis);
        let most = counts.iter().copied().max().unwrap_or(0);
        if most > 0 {
            let bin_w = PLOT_W / HISTOGRAM_BINS as f32;
            for (b, &n) in counts.iter().enumerate() {
                if n > 0 {
                    // Tallest bin fills the row; at least a pixel for any sample.
                    let h = ((HIST_H - 4.0) * n as f32 / most as f32).max(1.0);
                    let x0 = left + bin_w * b as f32;
                    let y1 = y + row_h - 3.0;
                    c.rect(x0, y1 - h, x0 + bin_w - 1.0, y1, HISTOGRAM, true);
                }
            }
        }
        for (j, (v, colour)) in [row.p50_ms, row.p99_ms, row.max_ms]
            .into_iter()
            .zip(BAR_COLOURS)
            .enumerate()
        {
            if let Some(x) = x_of(v, axis) {
                let y0 = y + 4.0 + (BAR_H + 1.0) * j as f32;
                c.rect(left, y0, left + x.max(1.0), y0 + BAR_H, colour, true);
            }
        }
    }
    c.line(left, TOP - 4.0, left, bottom, INK, 1.0);
    c.line(left, bottom, left + PLOT_W, bottom, INK, 1.0);
    c.save_png(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(p50: f64, p99: f64, max: f64) -> LatencyRow<'static> {
        LatencyRow {
            name: "x",
            p50_ms: p50,
            p99_ms: p99,
            max_ms: max,
            samples_ms: &[],
        }
    }

    #[test]
    fn histogram_bins_are_log_spaced_over_the_axis() {
        let axis = (-1, 1); // 0.1 … 10 ms over HISTOGRAM_BINS bins
        let c = log_histogram(
            &[0.1, 1.0, 1.0, 9.99, 10.0, 0.0, -1.0, f64::NAN, 100.0],
            axis,
        );
        assert_eq!(c.len(), HISTOGRAM_BINS);
        assert_eq!(c[0], 1, "0.1 ms: the first bin");
        assert_eq!(c[HISTOGRAM_BINS / 2], 2, "1 ms: the middle bin");
        assert_eq!(c[HISTOGRAM_BINS - 1], 2, "9.99 and 10 ms: the last bin");
        assert_eq!(
            c.iter().sum::<u64>(),
            5,
            "0, negatives, NaN and off-axis left out"
        );
    }

    #[test]
    fn the_axis_spans_whole_decades_around_the_positive_figures() {
        assert_eq!(
            decades(&[row(0.013, 0.5, 2.0), row(0.0, 120.0, f64::NAN)]),
            Some((-2, 3))
        );
        assert_eq!(decades(&[row(1.0, 1.0, 1.0)]), Some((0, 1)));
        assert_eq!(decades(&[row(0.0, -1.0, f64::NAN)]), None);
    }

    #[test]
    fn figures_map_to_their_log_position() {
        let axis = (-1, 1);
        assert_eq!(x_of(0.1, axis), Some(0.0));
        assert_eq!(x_of(1.0, axis), Some(PLOT_W / 2.0));
        assert_eq!(x_of(10.0, axis), Some(PLOT_W));
        assert_eq!(x_of(0.0, axis), None);
    }

    #[test]
    fn decade_labels_are_plain_numbers() {
        assert_eq!(decade_label(-2), "0.01");
        assert_eq!(decade_label(0), "1");
        assert_eq!(decade_label(2), "100");
    }

    #[test]
    fn the_chart_draws_its_bars_and_refuses_nothing_to_draw() {
        let dir = std::env::temp_dir().join(format!("midmoe-plot-latency-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("chart.png");
        let samples = [0.9, 1.0, 1.1, 5.0];
        let rows = [
            row(0.5, 1.0, 2.0),
            LatencyRow {
                name: "with samples",
                samples_ms: &samples,
                ..row(1.0, 4.0, 5.0)
            },
        ];
        latency_chart_png(&path, "title", &rows).unwrap();
        let (w, h, rgb) = crate::tests::decode(&path);
        assert!(w > PLOT_W as u32 && h > TOP as u32, "{w}x{h}");
        for colour in BAR_COLOURS.into_iter().chain([HISTOGRAM]) {
            assert!(
                rgb.chunks_exact(3).filter(|p| *p == colour).count() > 10,
                "{colour:?}"
            );
        }
        let e = latency_chart_png(&dir.join("none.png"), "t", &[row(0.0, f64::NAN, -1.0)]);
        assert!(matches!(e, Err(PlotError::Empty(_))), "{e:?}");
        assert!(!dir.join("none.png").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
