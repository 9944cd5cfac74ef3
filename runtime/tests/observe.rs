//! The observation sources: synthetic cameras (always) and ALOHA episode replay (feature
//! `hdf5`, against the files scripts/golden/make_episode.py writes into tests/data).

use midmoe_alloc_count::allocations_in;
use midmoe_rig::Rig;
use runtime::observe::synthetic::{SHAPE_COUNT, Shape, ShapeKind};
use runtime::observe::{Camera, CameraError, SyntheticCamera, aloha_synthetic_cameras};

// Counts only the threads that opt in, so libtest's other threads (running other tests at
// the same time) do not count.
#[global_allocator]
static GLOBAL: midmoe_alloc_count::CountingAllocator = midmoe_alloc_count::CountingAllocator;

const MS: u64 = 1_000_000;

fn frame(cam: &mut impl Camera, now_ns: u64) -> Vec<u8> {
    let mut out = vec![0u8; cam.frame_len()];
    cam.capture(now_ns, &mut out).unwrap();
    out
}

/// Mean (row, column) of the pixels of exactly `colour`, and how many there are.
fn centroid(img: &[u8], width: usize, colour: [u8; 3]) -> (f64, f64, usize) {
    let (mut sy, mut sx, mut n) = (0usize, 0usize, 0usize);
    for (i, px) in img.chunks_exact(3).enumerate() {
        if px == colour {
            sy += i / width;
            sx += i % width;
            n += 1;
        }
    }
    (sy as f64 / n.max(1) as f64, sx as f64 / n.max(1) as f64, n)
}

#[test]
fn synthetic_frames_are_a_pure_function_of_seed_index_and_time() {
    let mut a = SyntheticCamera::new("a", 2, 120, 160, 42);
    let mut b = SyntheticCamera::new("b", 2, 120, 160, 42);
    let t = 1_234 * MS;
    let fa = frame(&mut a, t);
    // b has captured other instants first: no hidden state may leak into the image.
    frame(&mut b, 7 * MS);
    frame(&mut b, 999_999 * MS);
    assert_eq!(fa, frame(&mut b, t));
    assert_eq!(fa, frame(&mut a, t), "the same camera again");
}

#[test]
fn synthetic_frames_differ_across_time_cameras_and_seeds() {
    let t = 500 * MS;
    let base = frame(&mut SyntheticCamera::new("c", 0, 96, 128, 1), t);
    assert_ne!(
        base,
        frame(&mut SyntheticCamera::new("c", 0, 96, 128, 1), t + 40 * MS)
    );
    assert_ne!(
        base,
        frame(&mut SyntheticCamera::new("c", 1, 96, 128, 1), t)
    );
    assert_ne!(
        base,
        frame(&mut SyntheticCamera::new("c", 0, 96, 128, 2), t)
    );
}

#[test]
fn shapes_are_drawn_where_reported_and_move_smoothly() {
    let (h, w) = (480, 640);
    for index in 0..4 {
        let mut cam = SyntheticCamera::new("cam", index, h, w, 9);
        let mut top_centres = Vec::new();
        for step in 0..25u64 {
            let t = step * 200 * MS;
            let img = frame(&mut cam, t);
            let shapes: [Shape; SHAPE_COUNT] = cam.shapes_at(t);
            // The last shape is drawn on top: its colour's centroid is its centre exactly.
            let top = shapes[SHAPE_COUNT - 1];
            let (cy, cx, n) = centroid(&img, w, top.colour);
            assert!(n > 0, "camera {index} step {step}: top shape not drawn");
            assert_eq!((cy, cx), (top.centre_y as f64, top.centre_x as f64));
            let area = (2 * top.half_height + 1) * (2 * top.half_width + 1);
            assert_eq!(top.kind, ShapeKind::Rect);
            assert_eq!(
                n, area,
                "camera {index} step {step}: a rectangle covers its extent"
            );
            top_centres.push((top.centre_y, top.centre_x));
            // Smooth: within one 50 Hz frame no shape jumps more than 5 % of the width.
            for (now, next) in shapes.iter().zip(cam.shapes_at(t + 20 * MS)) {
                let d = now.centre_x.abs_diff(next.centre_x) + now.centre_y.abs_diff(next.centre_y);
                assert!(
                    d * 20 < w,
                    "camera {index} step {step}: a shape jumped {d} px"
                );
            }
        }
        top_centres.dedup();
        assert!(
            top_centres.len() > 20,
            "camera {index}: the top shape barely moves: {top_centres:?}"
        );
    }
}

#[test]
fn background_is_grey_and_shapes_are_not() {
    let mut cam = SyntheticCamera::new("cam", 3, 48, 64, 5);
    let t = 3_000 * MS;
    let img = frame(&mut cam, t);
    let colours: Vec<[u8; 3]> = cam.shapes_at(t).iter().map(|s| s.colour).collect();
    for (i, c) in colours.iter().enumerate() {
        assert!(
            !(c[0] == c[1] && c[1] == c[2]),
            "shape colour {c:?} is grey"
        );
        assert!(!colours[..i].contains(c), "two shapes share {c:?}");
    }
    for px in img.chunks_exact(3) {
        let grey = px[0] == px[1] && px[1] == px[2];
        assert!(
            grey || colours.iter().any(|c| c == px),
            "stray pixel {px:?}"
        );
    }
}

#[test]
fn synthetic_capture_reports_sequence_and_time() {
    let mut cam = SyntheticCamera::new("cam", 0, 4, 4, 0);
    let mut out = vec![0u8; 48];
    for (i, t) in [10, 10, 30_000_000].into_iter().enumerate() {
        let meta = cam.capture(t, &mut out).unwrap();
        assert_eq!((meta.seq, meta.time_ns), (i as u64, t));
    }
}

#[test]
fn wrong_buffer_is_an_error_not_a_panic() {
    let mut cam = SyntheticCamera::new("cam", 0, 48, 64, 0);
    for len in [0, 48 * 64 * 3 - 1, 48 * 64 * 3 + 1] {
        let mut out = vec![0u8; len];
        match cam.capture(0, &mut out) {
            Err(CameraError::WrongBuffer { want, got }) => assert_eq!((want, got), (9216, len)),
            other => panic!("{len} bytes: {other:?}"),
        }
    }
}

#[test]
fn aloha_cameras_are_four_distinct_named_views() {
    let mut cams = aloha_synthetic_cameras(48, 64, 3);
    let names: Vec<&str> = cams.iter().map(|c| c.name()).collect();
    assert_eq!(names, Rig::aloha_sim().camera_names());
    let frames: Vec<Vec<u8>> = cams.iter_mut().map(|c| frame(c, 100 * MS)).collect();
    // The run time holds cameras of mixed kinds as trait objects.
    let mut boxed: Vec<Box<dyn Camera>> = cams.into_iter().map(|c| Box::new(c) as _).collect();
    let mut out = vec![0u8; boxed[1].frame_len()];
    boxed[1].capture(100 * MS, &mut out).unwrap();
    assert_eq!(out, frames[1]);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.len(), 48 * 64 * 3);
        assert!(!frames[..i].contains(f), "camera {i} repeats another");
    }
}

#[test]
fn synthetic_capture_allocates_nothing() {
    let mut cams = aloha_synthetic_cameras(480, 640, 11);
    let mut out = vec![0u8; 480 * 640 * 3];
    cams[0].capture(0, &mut out).unwrap();
    let n = allocations_in(|| {
        for (i, cam) in cams.iter_mut().enumerate() {
            for step in 0..5 {
                cam.capture(step * 20 * MS + i as u64, &mut out).unwrap();
            }
            let mut short = [0u8; 3];
            assert!(cam.capture(0, &mut short).is_err());
        }
    });
    assert_eq!(n, 0, "capture allocated {n} times");
}

#[cfg(feature = "hdf5")]
mod replay {
    use super::*;
    use runtime::observe::replay::ALOHA_FRAME_PERIOD_NS;
    use runtime::observe::{Episode, ReplayCamera, ReplayError};
    use std::path::PathBuf;
    use std::sync::Arc;

    const T: usize = 20;
    const H: usize = 48;
    const W: usize = 64;

    fn data(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data")
            .join(name)
    }

    // The formulas of scripts/golden/make_episode.py.
    fn pixel(t: usize, c: usize, y: usize, x: usize, ch: usize) -> u8 {
        ((t * 7 + c * 50 + x + y + ch * 3) % 256) as u8
    }
    fn qpos(t: usize, j: usize) -> f64 {
        (0.3 * t as f64 + 0.5 * j as f64).sin()
    }
    fn action(t: usize, j: usize) -> f64 {
        (0.2 * t as f64 + 0.25 * j as f64).cos() * 0.5 + 0.01 * j as f64
    }

    fn expected_frame(c: usize, t: usize) -> Vec<u8> {
        let mut v = Vec::with_capacity(H * W * 3);
        for y in 0..H {
            for x in 0..W {
                for ch in 0..3 {
                    v.push(pixel(t, c, y, x, ch));
                }
            }
        }
        v
    }

    fn check_episode(ep: &Episode) {
        assert_eq!(ep.len(), T);
        assert_eq!(ep.camera_names(), Rig::aloha_sim().camera_names());
        assert_eq!(ep.image_shape(), (H, W));
        assert_eq!(ep.dim(), 14);
        let mut out = vec![0u8; H * W * 3];
        for c in 0..4 {
            for t in 0..T {
                ep.read_frame(c, t, &mut out).unwrap();
                assert!(out == expected_frame(c, t), "camera {c} step {t}");
            }
        }
        for t in 0..T {
            for j in 0..14 {
                let (q, a) = (ep.qpos(t)[j], ep.action(t)[j]);
                assert!(
                    (f64::from(q) - qpos(t, j)).abs() < 1e-6,
                    "qpos[{t},{j}] = {q}"
                );
                assert!(
                    (f64::from(a) - action(t, j)).abs() < 1e-6,
                    "action[{t},{j}] = {a}"
                );
            }
        }
        assert!(ep.qpos(T).is_empty() && ep.action(T).is_empty());
    }

    #[test]
    fn episode_values_follow_the_generating_formulas() {
        check_episode(&Episode::open(&data("aloha_tiny.hdf5")).unwrap());
    }

    #[test]
    fn float32_joint_data_is_accepted() {
        check_episode(&Episode::open(&data("aloha_tiny_f32.hdf5")).unwrap());
    }

    #[test]
    fn replay_camera_follows_the_clock_and_holds_the_last_frame() {
        let ep = Arc::new(Episode::open(&data("aloha_tiny.hdf5")).unwrap());
        let start = 5_000 * MS;
        let mut cam = ReplayCamera::new(Arc::clone(&ep), 2, start).unwrap();
        assert_eq!(
            (cam.name(), cam.height(), cam.width()),
            ("cam_left_wrist", H, W)
        );
        let mut out = vec![0u8; H * W * 3];
        let period = ALOHA_FRAME_PERIOD_NS;
        // Before the start: step 0.
        let meta = cam.capture(start - 3 * period, &mut out).unwrap();
        assert_eq!(meta.seq, 0);
        assert!(out == expected_frame(2, 0));
        for step in [0, 1, 2, 7, 19] {
            for within in [0, period / 2, period - 1] {
                let now = start + step as u64 * period + within;
                let meta = cam.capture(now, &mut out).unwrap();
                assert_eq!((meta.seq, meta.time_ns), (step as u64, now));
                assert!(out == expected_frame(2, step), "step {step} +{within} ns");
                assert!(!cam.ended());
            }
        }
        let meta = cam.capture(start + 20 * period, &mut out).unwrap();
        assert_eq!(meta.seq, 19);
        assert!(out == expected_frame(2, 19), "holds the last frame");
        assert!(cam.ended());

        let mut slow = ReplayCamera::new(ep, 0, 0)
            .unwrap()
            .with_period_ns(100 * MS);
        assert_eq!(slow.capture(350 * MS, &mut out).unwrap().seq, 3);
        assert!(out == expected_frame(0, 3));
    }

    #[test]
    fn reading_frames_allocates_nothing() {
        for name in ["aloha_tiny.hdf5", "aloha_tiny_f32.hdf5"] {
            let ep = Arc::new(Episode::open(&data(name)).unwrap());
            let mut cams = ReplayCamera::all(&ep, 0);
            let mut out = vec![0u8; H * W * 3];
            ep.read_frame(0, 0, &mut out).unwrap();
            let n = allocations_in(|| {
                for t in 0..T {
                    for c in 0..4 {
                        ep.read_frame(c, t, &mut out).unwrap();
                    }
                }
                for step in 0..T as u64 + 3 {
                    for cam in cams.iter_mut() {
                        cam.capture(step * ALOHA_FRAME_PERIOD_NS, &mut out).unwrap();
                    }
                }
            });
            assert_eq!(n, 0, "{name}: reading frames allocated {n} times");
            assert!(
                out == expected_frame(3, T - 1),
                "{name}: the last read is right"
            );
        }
    }

    #[test]
    fn bad_arguments_are_errors() {
        let ep = Arc::new(Episode::open(&data("aloha_tiny.hdf5")).unwrap());
        let mut out = vec![0u8; H * W * 3];
        assert!(matches!(
            ep.read_frame(4, 0, &mut out),
            Err(ReplayError::NoSuchCamera {
                camera: 4,
                cameras: 4
            })
        ));
        assert!(matches!(
            ep.read_frame(0, T, &mut out),
            Err(ReplayError::NoSuchStep { t: T, len: T })
        ));
        assert!(matches!(
            ep.read_frame(0, 0, &mut out[1..]),
            Err(ReplayError::WrongBuffer { .. })
        ));
        assert!(ReplayCamera::new(Arc::clone(&ep), 4, 0).is_err());
        let mut cam = ReplayCamera::new(ep, 0, 0).unwrap();
        assert!(matches!(
            cam.capture(0, &mut out[..10]),
            Err(CameraError::WrongBuffer {
                want: 9216,
                got: 10
            })
        ));
    }

    fn open_err(name: &str) -> ReplayError {
        match Episode::open(&data(name)) {
            Ok(_) => panic!("{name} opened"),
            Err(e) => e,
        }
    }

    #[test]
    fn unreadable_files_are_refused() {
        for name in [
            "bad_not_hdf5.hdf5",
            "bad_truncated.hdf5",
            "no_such_file.hdf5",
        ] {
            let e = open_err(name);
            assert!(matches!(e, ReplayError::Open { .. }), "{name}: {e}");
            assert!(e.to_string().contains(name), "{name}: {e}");
        }
    }

    #[test]
    fn layout_errors_name_the_dataset_and_what_is_wrong() {
        match open_err("bad_no_action.hdf5") {
            ReplayError::Missing { dataset } => assert_eq!(dataset, "action"),
            e => panic!("{e}"),
        }
        match open_err("bad_mismatched_t.hdf5") {
            ReplayError::WrongShape {
                dataset, want, got, ..
            } => {
                assert_eq!(dataset, "action");
                assert_eq!((want, got), (vec![T, 14], vec![T - 1, 14]));
            }
            e => panic!("{e}"),
        }
        match open_err("bad_qpos_width.hdf5") {
            ReplayError::WrongShape {
                dataset, want, got, ..
            } => {
                assert_eq!(dataset, "action");
                assert_eq!((want, got), (vec![T, 14], vec![T, 13]));
            }
            e => panic!("{e}"),
        }
        match open_err("bad_image_rank.hdf5") {
            ReplayError::WrongRank { dataset, want, got } => {
                assert_eq!(dataset, "observations/images/cam_low");
                assert_eq!((want, got), (4, vec![T, H, W]));
            }
            e => panic!("{e}"),
        }
        match open_err("bad_image_dtype.hdf5") {
            ReplayError::WrongDtype { dataset, want, got } => {
                assert_eq!(dataset, "observations/images/cam_left_wrist");
                assert_eq!((want, got.as_str()), ("uint8", "uint16"));
            }
            e => panic!("{e}"),
        }
        match open_err("bad_camera_size.hdf5") {
            ReplayError::WrongShape {
                dataset, want, got, ..
            } => {
                assert_eq!(dataset, "observations/images/cam_right_wrist");
                assert_eq!((want, got), (vec![T, H, W, 3], vec![T, 40, W, 3]));
            }
            e => panic!("{e}"),
        }
        let e = open_err("bad_compressed.hdf5");
        assert!(
            matches!(&e, ReplayError::Compressed { dataset } if dataset == "observations/images/cam_high"),
            "{e}"
        );
        assert!(e.to_string().contains("JPEG"), "{e}");
        // ALOHA's flag alone refuses (the good files carry compress = False and open).
        let e = open_err("bad_compress_attr.hdf5");
        assert!(matches!(&e, ReplayError::Compressed { .. }), "{e}");
    }

    #[test]
    fn other_camera_sets_open_by_name() {
        let ep = Episode::open_with_cameras(&data("aloha_tiny.hdf5"), &["cam_low"]).unwrap();
        assert_eq!(ep.camera_names(), ["cam_low"]);
        let mut out = vec![0u8; H * W * 3];
        ep.read_frame(0, 5, &mut out).unwrap();
        assert!(out == expected_frame(1, 5));
        let e = Episode::open_with_cameras(&data("aloha_tiny.hdf5"), &["cam_top"]).unwrap_err();
        assert!(
            matches!(&e, ReplayError::Missing { dataset } if dataset == "observations/images/cam_top")
        );
        assert!(matches!(
            Episode::open_with_cameras(&data("aloha_tiny.hdf5"), &[]),
            Err(ReplayError::NoCameras)
        ));
    }
}
