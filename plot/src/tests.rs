use super::histogram::{bin_counts, tick_label};
use super::*;

const BG: [u8; 3] = [0, 0, 0];
const RED: [u8; 3] = [255, 0, 0];

fn lit(c: &Canvas) -> Vec<(u32, u32)> {
    let mut out = Vec::new();
    for y in 0..c.height() {
        for x in 0..c.width() {
            if c.pixel(x, y) != Some(BG) {
                out.push((x, y));
            }
        }
    }
    out
}

/// A fresh directory under the system temp dir for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-plot-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub(crate) fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let file = std::io::BufReader::new(File::open(path).unwrap());
    let mut reader = png::Decoder::new(file).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

#[test]
fn horizontal_line_lights_exactly_its_row_and_span() {
    let mut c = Canvas::new(10, 6, BG);
    c.line(2.0, 3.0, 6.0, 3.0, RED, 1.0);
    let want: Vec<(u32, u32)> = (2..=6).map(|x| (x, 3)).collect();
    assert_eq!(lit(&c), want);
    assert_eq!(c.pixel(4, 3), Some(RED));
}

#[test]
fn thick_line_covers_its_width() {
    let mut c = Canvas::new(10, 10, BG);
    c.line(5.0, 1.0, 5.0, 8.0, RED, 3.0);
    // Half-width 1.5: columns 4, 5, 6; caps add nothing beyond rows 1..=8 at x=5 ± 1.5 vertically
    // except the rounded ends, which reach rows 0 and 9 only in column 5 (distance 1 ≤ 1.5).
    for y in 1..=8 {
        for x in 4..=6 {
            assert_eq!(c.pixel(x, y), Some(RED), "({x},{y})");
        }
        assert_eq!(c.pixel(3, y), Some(BG));
        assert_eq!(c.pixel(7, y), Some(BG));
    }
    assert_eq!(c.pixel(5, 0), Some(RED));
    assert_eq!(c.pixel(5, 9), Some(RED));
    assert_eq!(c.pixel(4, 0), Some(RED)); // √2 ≈ 1.41 ≤ 1.5
}

#[test]
fn diagonal_line_is_connected() {
    let mut c = Canvas::new(20, 20, BG);
    c.line(0.0, 0.0, 19.0, 7.0, RED, 1.0);
    // Every column has at least one lit pixel, and the ends are lit.
    for x in 0..20 {
        assert!(
            (0..20).any(|y| c.pixel(x, y) == Some(RED)),
            "column {x} empty"
        );
    }
    assert_eq!(c.pixel(0, 0), Some(RED));
    assert_eq!(c.pixel(19, 7), Some(RED));
}

#[test]
fn filled_and_outlined_rectangles() {
    let mut c = Canvas::new(10, 10, BG);
    c.rect(5.0, 5.0, 2.0, 2.0, RED, true);
    assert_eq!(lit(&c).len(), 16);
    assert!(
        lit(&c)
            .iter()
            .all(|&(x, y)| (2..=5).contains(&x) && (2..=5).contains(&y))
    );

    let mut c = Canvas::new(10, 10, BG);
    c.rect(2.0, 2.0, 5.0, 5.0, RED, false);
    assert_eq!(lit(&c).len(), 12); // the 4×4 border
    assert_eq!(c.pixel(3, 3), Some(BG));
    assert_eq!(c.pixel(2, 4), Some(RED));
}

#[test]
fn disc_covers_pixels_within_radius() {
    let mut c = Canvas::new(11, 11, BG);
    c.disc(5.0, 5.0, 2.0, RED);
    // Centres within distance 2 of (5,5): 1 + 4 (d=1) + 4 (d=√2) + 4 (d=2) = 13.
    assert_eq!(lit(&c).len(), 13);
    assert_eq!(c.pixel(7, 5), Some(RED));
    assert_eq!(c.pixel(7, 6), Some(BG)); // √5 > 2

    let mut c = Canvas::new(5, 5, BG);
    c.disc(2.0, 2.0, 0.0, RED);
    assert_eq!(lit(&c), vec![(2, 2)]);
}

#[test]
fn text_draws_inside_its_box_only() {
    let mut c = Canvas::new(40, 20, BG);
    c.text(3.0, 4.0, "H1", RED, 2);
    let pixels = lit(&c);
    assert!(!pixels.is_empty());
    let w = Canvas::text_width("H1", 2);
    assert_eq!(w, 22);
    for &(x, y) in &pixels {
        assert!(
            (3..3 + w).contains(&x) && (4..4 + 14).contains(&y),
            "({x},{y})"
        );
    }
    // 'H' at scale 2: its left column is fully lit over 7 font rows = 14 pixel rows.
    for y in 4..18 {
        assert_eq!(c.pixel(3, y), Some(RED));
    }
    // The middle bar of 'H' is row 3 of the glyph: pixel rows 10..12, columns 3..13.
    assert_eq!(c.pixel(7, 10), Some(RED));
    assert_eq!(c.pixel(7, 8), Some(BG));
}

#[test]
fn drawing_clips_to_the_canvas() {
    let mut c = Canvas::new(8, 8, BG);
    c.line(-100.0, 4.0, 100.0, 4.0, RED, 1.0);
    assert_eq!(lit(&c), (0..8).map(|x| (x, 4)).collect::<Vec<_>>());

    let mut c = Canvas::new(8, 8, BG);
    c.line(-50.0, -50.0, -10.0, -3.0, RED, 5.0);
    c.rect(20.0, 20.0, 30.0, 30.0, RED, true);
    c.disc(-20.0, 3.0, 5.0, RED);
    c.text(100.0, 100.0, "HELLO", RED, 3);
    c.line(1e30, 1e30, 2e30, -1e30, RED, 1e20);
    assert!(lit(&c).is_empty());

    let mut c = Canvas::new(8, 8, BG);
    c.rect(-5.0, -5.0, 1.0, 1.0, RED, true);
    assert_eq!(lit(&c), vec![(0, 0), (1, 0), (0, 1), (1, 1)]);
    c.text(-3.0, -3.0, "8", RED, 1); // partly off-canvas: no panic
}

#[test]
fn nan_and_infinite_coordinates_draw_nothing() {
    let mut c = Canvas::new(8, 8, BG);
    c.line(f32::NAN, 1.0, 5.0, 5.0, RED, 1.0);
    c.line(1.0, 1.0, f32::INFINITY, 5.0, RED, 1.0);
    c.rect(1.0, f32::NAN, 5.0, 5.0, RED, true);
    c.rect(1.0, 1.0, 5.0, f32::NEG_INFINITY, RED, false);
    c.disc(3.0, 3.0, f32::NAN, RED);
    c.disc(f32::NAN, 3.0, 2.0, RED);
    c.text(f32::NAN, 0.0, "X", RED, 1);
    assert!(lit(&c).is_empty());
    // A NaN thickness falls back to a thin line rather than nothing.
    c.line(0.0, 0.0, 3.0, 0.0, RED, f32::NAN);
    assert_eq!(lit(&c).len(), 4);
}

#[test]
fn polyline_breaks_at_a_nan_point() {
    let mut c = Canvas::new(12, 4, BG);
    c.polyline(
        &[
            (0.0, 1.0),
            (3.0, 1.0),
            (f32::NAN, 0.0),
            (6.0, 2.0),
            (9.0, 2.0),
        ],
        RED,
        1.0,
    );
    let pixels = lit(&c);
    assert!(pixels.contains(&(0, 1)) && pixels.contains(&(3, 1)));
    assert!(pixels.contains(&(6, 2)) && pixels.contains(&(9, 2)));
    assert!(!pixels.contains(&(4, 1)) && !pixels.contains(&(5, 2)));
    assert_eq!(pixels.len(), 8);
}

#[test]
fn from_rgb_scales_by_whole_pixels_and_checks_its_input() {
    let rgb = [1, 2, 3, 4, 5, 6]; // 2×1
    let c = Canvas::from_rgb(2, 1, &rgb, 2).unwrap();
    assert_eq!((c.width(), c.height()), (4, 2));
    assert_eq!(c.pixel(1, 1), Some([1, 2, 3]));
    assert_eq!(c.pixel(2, 0), Some([4, 5, 6]));
    assert_eq!(c.pixel(4, 0), None);
    assert!(matches!(
        Canvas::from_rgb(2, 2, &rgb, 1),
        Err(PlotError::BadImage {
            want: 12,
            got: 6,
            ..
        })
    ));
    assert!(matches!(
        Canvas::from_rgb(2, 1, &rgb, 0),
        Err(PlotError::BadImage { .. })
    ));
    assert!(matches!(
        Canvas::from_rgb(u32::MAX, u32::MAX, &rgb, 1),
        Err(PlotError::BadImage { .. })
    ));
}

#[test]
fn png_round_trips_through_the_decoder() {
    let dir = scratch("roundtrip");
    let mut c = Canvas::new(9, 5, [10, 20, 30]);
    c.disc(4.0, 2.0, 1.0, RED);
    c.line(0.0, 4.0, 8.0, 4.0, [0, 255, 0], 1.0);
    let path = dir.join("frame.png");
    c.save_png(&path).unwrap();
    let (w, h, bytes) = decode(&path);
    assert_eq!((w, h), (9, 5));
    assert_eq!(bytes, c.rgb());
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("frame.png")]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_failed_save_leaves_nothing_behind() {
    let dir = scratch("failed");
    // The target is an existing directory: the rename fails after the PNG was encoded.
    let target = dir.join("taken");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("keep"), b"x").unwrap();
    let c = Canvas::new(4, 4, RED);
    assert!(matches!(c.save_png(&target), Err(PlotError::Io { .. })));
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        names,
        vec![std::ffi::OsString::from("taken")],
        "temporary left behind"
    );
    // A missing directory: nothing is created anywhere.
    let missing = dir.join("no/such/dir/plot.png");
    assert!(matches!(c.save_png(&missing), Err(PlotError::Io { .. })));
    assert!(!dir.join("no").exists());
    // An empty canvas is refused before touching the disk.
    let empty = dir.join("empty.png");
    assert!(matches!(
        Canvas::new(0, 3, BG).save_png(&empty),
        Err(PlotError::Empty(_))
    ));
    assert!(!empty.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bins_count_values_with_the_last_bin_closed() {
    let v = [0.0, 0.1, 0.25, 0.5, 0.74, 0.75, 1.0];
    assert_eq!(bin_counts(&v, 4, 0.0, 1.0), vec![2, 1, 2, 2]);
    assert_eq!(bin_counts(&[3.0, 3.0], 3, 3.0, 3.0), vec![2, 0, 0]);
}

#[test]
fn tick_labels_are_short() {
    assert_eq!(tick_label(0.0), "0");
    assert_eq!(tick_label(0.5), "0.5");
    assert_eq!(tick_label(12.0), "12");
    assert_eq!(tick_label(-0.125), "-0.125");
    assert_eq!(tick_label(1.5e-6), "1.50e-6");
}

#[test]
fn histogram_writes_a_png_with_bars_and_refuses_bad_input() {
    let dir = scratch("hist");
    let path = dir.join("hist.png");
    let values: Vec<f64> = (0..100).map(|i| (i % 10) as f64 / 10.0).collect();
    histogram_png(&path, &values, 10, "weights", "w").unwrap();
    let (w, h, bytes) = decode(&path);
    assert_eq!((w, h), (640, 400));
    let bar = [70u8, 110, 200];
    let bar_pixels = bytes.chunks_exact(3).filter(|p| *p == bar).count();
    // Ten equal bars filling the plot height: most of the plot area is bar colour.
    assert!(bar_pixels > 100_000, "{bar_pixels} bar pixels");

    let single = dir.join("single.png");
    histogram_png(&single, &[2.0; 5], 4, "one value", "x").unwrap();
    assert!(single.exists());

    let bad = dir.join("bad.png");
    assert!(matches!(
        histogram_png(&bad, &[], 10, "t", "x"),
        Err(PlotError::Empty(_))
    ));
    assert!(matches!(
        histogram_png(&bad, &[1.0], 0, "t", "x"),
        Err(PlotError::Empty(_))
    ));
    assert!(matches!(
        histogram_png(&bad, &[1.0, f64::NAN], 3, "t", "x"),
        Err(PlotError::NonFinite { index: 1, .. })
    ));
    assert!(!bad.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn write_atomic_replaces_the_file_whole() {
    let dir = scratch("atomic");
    let path = dir.join("summary.json");
    write_atomic(&path, b"first").unwrap();
    write_atomic(&path, b"second").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"second");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn paste_copies_a_canvas_into_place_and_clips_at_the_edges() {
    let mut dst = Canvas::new(6, 4, BG);
    let src = Canvas::new(3, 2, RED);
    dst.paste(&src, 1, 1);
    let want: Vec<(u32, u32)> = (1..=2).flat_map(|y| (1..=3).map(move |x| (x, y))).collect();
    assert_eq!(lit(&dst), want);
    // Past the right and bottom edges: only what fits.
    let mut dst = Canvas::new(4, 3, BG);
    dst.paste(&src, 2, 2);
    assert_eq!(lit(&dst), vec![(2, 2), (3, 2)]);
}

#[test]
fn rate_chart_draws_one_bar_per_rate_and_refuses_nan() {
    let dir = scratch("rates");
    let path = dir.join("rates.png");
    let bars = [
        RateBar {
            label: "moe".into(),
            rate: 0.5,
            interval: [0.36, 0.64],
        },
        RateBar {
            label: "no experts".into(),
            rate: 0.0,
            interval: [0.0, 0.07],
        },
    ];
    rate_chart_png(&path, &bars, "lift success").unwrap();
    let (w, h, rgb) = decode(&path);
    assert_eq!(h, 400);
    // The first bar's fill colour is there at half height; the second bar (0%) has none.
    let px = |x: u32, y: u32| {
        let i = ((y * w + x) * 3) as usize;
        [rgb[i], rgb[i + 1], rgb[i + 2]]
    };
    let fill = [70, 110, 200];
    let y_quarter = 320 - 70; // 25% of the 280 px axis above the bottom
    assert_eq!(px(70 + 15 + 10, y_quarter), fill);
    assert_ne!(px(70 + 15 + 90 + 10, y_quarter), fill);
    let bad = [RateBar {
        label: "x".into(),
        rate: f64::NAN,
        interval: [0.0, 1.0],
    }];
    assert!(matches!(
        rate_chart_png(&dir.join("bad.png"), &bad, "t"),
        Err(PlotError::NonFinite { .. })
    ));
    assert!(!dir.join("bad.png").exists());
}
