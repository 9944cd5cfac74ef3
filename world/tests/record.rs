//! Recording scripted demonstrations as ALOHA HDF5 episodes, read back with the episodes'
//! reader (`midmoe_episode`). Needs the Python world (mujoco, gym-aloha): without it the tests print
//! SKIPPED and pass, unless MIDMOE_REQUIRE_WORLD=1, where they fail.

use std::io::Write;
use std::path::{Path, PathBuf};

use firmware_bridge::arm::ArmDescription;
use midmoe_episode::Episode;
use midmoe_world::WorldError;
use midmoe_world::cameras::project;
use midmoe_world::gripper::FingerMapping;
use midmoe_world::physics::{CameraPose, Physics, choose_python};
use midmoe_world::plant::ArmPlant;
use midmoe_world::record::record_demo;
use midmoe_world::scripted::{START_FINGER_M, START_JOINTS, joint_limits};
use midmoe_world::task::Task;

const H: usize = 48;
const W: usize = 64;

/// The physics child, or `None` (after a loud SKIPPED line) when there is no Python world
/// and MIDMOE_REQUIRE_WORLD is not 1.
fn world_or_skip(test: &str) -> Option<Physics> {
    let python = choose_python(None);
    match Physics::spawn(&python) {
        Ok(p) => Some(p),
        Err(e) => {
            let required = std::env::var("MIDMOE_REQUIRE_WORLD").is_ok_and(|v| v == "1");
            assert!(
                !required,
                "MIDMOE_REQUIRE_WORLD=1 but the Python world ({}) does not start: {e}",
                python.display()
            );
            // Straight to stderr, past the test harness's capture, so a skip is seen.
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {test}: no Python world at {} ({e}); set MIDMOE_WORLD_PYTHON, or \
                 MIDMOE_REQUIRE_WORLD=1 to make this fail",
                python.display()
            );
            None
        }
    }
}

fn setup() -> ([ArmPlant; 2], [(f64, f64); 6]) {
    let arm = ArmDescription::aloha_follower();
    let plants = [
        ArmPlant::new(&arm, 0).expect("left plant"),
        ArmPlant::new(&arm, 8).expect("right plant"),
    ];
    (plants, joint_limits(&arm).expect("limits"))
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-record-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn read_f64(file: &hdf5::File, name: &str, shape: &[usize]) -> Vec<f64> {
    let ds = file
        .dataset(name)
        .unwrap_or_else(|e| panic!("/{name}: {e}"));
    assert_eq!(ds.shape(), shape, "/{name}");
    ds.read_raw::<f64>().expect(name)
}

fn attr_text(file: &hdf5::File, name: &str) -> String {
    file.attr(name)
        .and_then(|a| a.read_scalar::<hdf5::types::VarLenUnicode>())
        .unwrap_or_else(|e| panic!("attribute {name}: {e}"))
        .as_str()
        .to_owned()
}

#[test]
fn a_truncated_lift_demo_reads_back_in_the_aloha_layout_with_consistent_ground_truth() {
    let Some(mut physics) = world_or_skip("record lift") else {
        return;
    };
    let (plants, limits) = setup();
    let dir = temp_dir("lift");
    let out = dir.join("episode_0.hdf5");
    let steps = 12;
    let s = record_demo(
        &mut physics,
        &plants,
        Task::Lift,
        0,
        limits,
        (H, W),
        &out,
        Some(steps),
    )
    .expect("record");
    assert!(s.success, "{s:?}");
    assert_eq!((s.recorded_steps, s.truncated), (steps, true), "{s:?}");
    assert!(s.demo_steps > steps, "{s:?}");
    assert_eq!(s.path.as_deref(), Some(out.as_path()));
    assert_eq!(entries(&dir), ["episode_0.hdf5"], "no partial left");

    // The replay reader opens it (gzip chunks read transparently).
    let ep = Episode::open(&out).expect("replay opens the episode");
    assert_eq!((ep.len(), ep.image_shape(), ep.dim()), (steps, (H, W), 14));
    let g = FingerMapping::gym_aloha().finger_to_normalized(START_FINGER_M);
    assert!(
        (g - 0.0999).abs() < 1e-3,
        "gym-aloha's normalised start gripper, {g}"
    );
    let start: Vec<f64> = [START_JOINTS.to_vec(), vec![g]].concat().repeat(2);
    for (i, (&q, &want)) in ep.qpos(0).iter().zip(&start).enumerate() {
        assert!(
            (f64::from(q) - want).abs() < 1e-6,
            "qpos[0][{i}] {q} vs {want}"
        );
    }
    // The left arm holds its start pose: its commands are the start pose.
    for (i, (&a, &want)) in ep.action(0)[..7].iter().zip(&start).enumerate() {
        assert!(
            (f64::from(a) - want).abs() < 1e-6,
            "action[0][{i}] {a} vs {want}"
        );
    }
    // The right arm starts moving: action 0 is what produced qpos 1, not qpos 0.
    let right_moves = (7..13).any(|i| (ep.action(0)[i] - ep.qpos(0)[i]).abs() > 1e-7);
    assert!(right_moves, "action 0 {:?}", ep.action(0));

    let file = hdf5::File::open(&out).expect("hdf5 opens");
    assert_eq!(attr_text(&file, "task"), "lift");
    assert_eq!(attr_text(&file, "mujoco"), physics.versions().mujoco);
    assert_eq!(attr_text(&file, "assets_sha256").len(), 64);
    assert!(attr_text(&file, "camera_convention").contains("(W-1)/2"));
    let seed = file.attr("seed").and_then(|a| a.read_scalar::<u64>());
    assert_eq!(seed.expect("seed"), 0);
    for (name, want) in [("sim", true), ("truncated", true)] {
        let v = file.attr(name).and_then(|a| a.read_scalar::<bool>());
        assert_eq!(v.expect(name), want, "{name}");
    }
    let images = file
        .dataset("observations/images/cam_high")
        .expect("images");
    assert_eq!(images.chunk(), Some(vec![1, H, W, 3]));
    let filters = images.filters();
    assert!(
        filters
            .iter()
            .any(|f| matches!(f, hdf5::filters::Filter::Deflate(_))),
        "{filters:?}"
    );
    for name in ["observations/qvel", "action"] {
        read_f64(&file, name, &[steps, 14]);
    }
    let bases = read_f64(&file, "world/arm_bases", &[2, 7]);
    assert_eq!(&bases[..7], &[-0.469, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0]);
    // The right base turns by the scene's 3.1416 rad (7 µrad past π).
    let right = midmoe_world::scripted::right_base();
    let q = right.rotation.quaternion();
    let want = [
        right.translation.x,
        right.translation.y,
        right.translation.z,
        q.w,
        q.i,
        q.j,
        q.k,
    ];
    assert!((bases[7] - 0.469).abs() < 1e-12, "{bases:?}");
    for (got, want) in bases[7..].iter().zip(want) {
        assert!((got - want).abs() < 1e-12, "right base {bases:?} vs {want}");
    }
    let contacts = file.dataset("world/contacts").expect("contacts");
    assert_eq!(contacts.shape(), [steps, 2]);
    assert_eq!(&contacts.read_raw::<u8>().expect("contacts")[..2], &[0, 0]);
    let cube = read_f64(&file, "world/objects/box", &[steps, 7]);

    let mut frame = vec![0u8; H * W * 3];
    for (c, cam) in ["cam_high", "cam_low"].iter().enumerate() {
        let g = format!("world/cameras/{cam}");
        let pos = read_f64(&file, &format!("{g}/position"), &[steps, 3]);
        let xmat = read_f64(&file, &format!("{g}/xmat"), &[steps, 9]);
        let k = read_f64(&file, &format!("{g}/intrinsics"), &[3, 3]);
        let fovy = file
            .group(&g)
            .and_then(|g| g.attr("fovy_deg"))
            .and_then(|a| a.read_scalar::<f64>())
            .expect("fovy_deg");
        let f = (H as f64 / 2.0) / (fovy.to_radians() / 2.0).tan();
        assert_eq!(k, [f, 0.0, 31.5, 0.0, f, 23.5, 0.0, 0.0, 1.0]);
        let boxes = read_f64(&file, &format!("world/boxes/{cam}"), &[steps, 4]);
        for t in [0, steps - 1] {
            let b = &boxes[4 * t..4 * t + 4];
            assert!(
                b[0] >= -0.5 && b[1] >= -0.5 && b[2] <= W as f64 - 0.5 && b[3] <= H as f64 - 0.5,
                "{cam} box at {t} inside the image: {b:?}"
            );
            assert!(b[0] < b[2] && b[1] < b[3], "{cam} box at {t}: {b:?}");
            let pose = CameraPose {
                name: cam.to_string(),
                fovy_deg: fovy,
                pos: [pos[3 * t], pos[3 * t + 1], pos[3 * t + 2]],
                xmat: std::array::from_fn(|i| xmat[9 * t + i]),
            };
            let centre = [cube[7 * t], cube[7 * t + 1], cube[7 * t + 2]];
            let p = project(&pose, H, W, centre).expect("cube in front");
            let mid = [(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0];
            assert!(
                (p[0] - mid[0]).abs() < 0.5 && (p[1] - mid[1]).abs() < 0.5,
                "{cam} at {t}: box centre {mid:?}, projected cube centre {p:?}"
            );
            // The rendering agrees: the red cube's pixels lie in its box (a pixel's edge
            // may overlap it).
            let camera = ep.camera_names().iter().position(|n| n == cam).unwrap();
            assert_eq!(camera, c);
            ep.read_frame(camera, t, &mut frame).expect("frame");
            let mut red = 0;
            for (i, px) in frame.chunks_exact(3).enumerate() {
                if px[0] > 150 && px[1] < 60 && px[2] < 60 {
                    red += 1;
                    let (u, v) = ((i % W) as f64, (i / W) as f64);
                    assert!(
                        u >= b[0] - 1.0 && u <= b[2] + 1.0 && v >= b[1] - 1.0 && v <= b[3] + 1.0,
                        "{cam} at {t}: red pixel ({u}, {v}) outside the box {b:?}"
                    );
                }
            }
            assert!(red > 0, "{cam} at {t}: the cube is rendered");
        }
    }
    drop(ep);
    drop(file);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_output_path_or_a_failed_render_leaves_no_file() {
    let Some(mut physics) = world_or_skip("record errors") else {
        return;
    };
    let (plants, limits) = setup();
    let dir = temp_dir("errors");
    // A directory that does not exist: refused before the demonstration runs.
    let missing = dir.join("no/such/dir/episode.hdf5");
    let e = record_demo(
        &mut physics,
        &plants,
        Task::Lift,
        0,
        limits,
        (H, W),
        &missing,
        Some(2),
    )
    .expect_err("no directory");
    assert!(matches!(e, WorldError::File { .. }), "{e:?}");
    assert!(e.to_string().contains("no/such/dir"), "{e}");
    assert!(entries(&dir).is_empty(), "{:?}", entries(&dir));

    // Frames larger than the scene's offscreen buffer (640x480): the renderer refuses at
    // the first frame, after the file was created — the partial file goes.
    let out = dir.join("episode.hdf5");
    let e = record_demo(
        &mut physics,
        &plants,
        Task::Lift,
        0,
        limits,
        (2000, 2000),
        &out,
        Some(2),
    )
    .expect_err("oversized frames");
    assert!(matches!(e, WorldError::Physics(_)), "{e:?}");
    assert!(entries(&dir).is_empty(), "{:?}", entries(&dir));

    // The child carries on after a refused request, and a good recording replaces nothing
    // half-written.
    let s = record_demo(
        &mut physics,
        &plants,
        Task::Lift,
        0,
        limits,
        (H, W),
        &out,
        Some(2),
    )
    .expect("record after the error");
    assert_eq!(s.recorded_steps, 2);
    assert_eq!(entries(&dir), ["episode.hdf5"]);
    std::fs::remove_dir_all(&dir).ok();
}
