//! models::geometry: PoE forward kinematics against modern_robotics goldens and hand
//! derivations, the ALOHA rig, pinhole projection and the achieved trajectory τ.

use std::f64::consts::{FRAC_PI_2, PI};

use glam::{Quat, Vec2};
use models::geometry::{
    ALOHA_RIG_TOML, ArmSide, Bimanual, GeometryError, Horizon, PinholeCamera, PoeArm, RigConfig,
    ScrewAxis, TracePoint, achieved_trace, exp_twist,
};
use nalgebra::{Isometry3, Matrix4, Point3, Translation3, UnitQuaternion, Vector3};

const F: f64 = 296.3753;

fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b} (tol {tol})");
}

fn assert_matrix_close(a: &Matrix4<f64>, b: &Matrix4<f64>, tol: f64, what: &str) {
    for r in 0..4 {
        for c in 0..4 {
            assert_close(a[(r, c)], b[(r, c)], tol, &format!("{what} [{r},{c}]"));
        }
    }
}

#[test]
fn fk_at_zero_joints_is_m() {
    let arm = PoeArm::vx300s();
    let t = arm.forward_matrix(&[0.0; 6]);
    assert_eq!(t, arm.home.to_homogeneous());
    let p = arm.forward(&[0.0; 6]).translation.vector;
    assert_eq!(p, Vector3::new(0.536494, 0.0, 0.42705));
}

#[derive(serde::Deserialize)]
struct Golden {
    cases: Vec<GoldenCase>,
}

#[derive(serde::Deserialize)]
struct GoldenCase {
    name: String,
    joints: [f64; 6],
    #[serde(rename = "T")]
    t: [[f64; 4]; 4],
}

#[test]
fn fk_matches_modern_robotics_fkinspace() {
    let text = include_str!("golden/vx300s_fk.json");
    let golden: Golden = serde_json::from_str(text).unwrap();
    assert!(golden.cases.len() >= 8);
    assert!(
        golden
            .cases
            .iter()
            .filter(|c| c.name.starts_with("random"))
            .count()
            >= 4
    );
    let arm = PoeArm::vx300s();
    for case in &golden.cases {
        let want = Matrix4::from_fn(|r, c| case.t[r][c]);
        let got = arm.forward_matrix(&case.joints);
        assert_matrix_close(&got, &want, 1e-9, &case.name);
        // The isometry (quaternion) form agrees too.
        let iso = arm.forward(&case.joints).to_homogeneous();
        assert_matrix_close(&iso, &want, 1e-9, &format!("{} (isometry)", case.name));
    }
}

/// Hand derivations from policy.md's screw axes. A revolute axis (ω, v) passes through the
/// point q with v = −ω × q:
/// - shoulder: ω = ŷ, v = (−0.12705, 0, 0) → q = (0, 0, 0.12705) (ŷ × (0,0,h) = (h,0,0)).
///   M's origin relative to q is r = (0.536494, 0, 0.3). A rotation by θ about ŷ maps
///   (x, 0, z) to (x cos θ + z sin θ, 0, −x sin θ + z cos θ); θ = −π/2 gives (−z, 0, x) =
///   (−0.3, 0, 0.536494): the arm points straight up, end effector at
///   q + that = (−0.3, 0, 0.663544), rotated by −π/2 about ŷ.
/// - elbow: ω = ŷ, v = (−0.42705, 0, 0.05955) → q = (0.05955, 0, 0.42705); r = (0.476944,
///   0, 0); θ = +π/2 gives (0, 0, −0.476944): forearm straight down, end effector at
///   (0.05955, 0, 0.42705 − 0.476944) = (0.05955, 0, −0.049894).
/// - waist: ω = ẑ through the origin; θ = π/2 turns M's origin (0.536494, 0, 0.42705)
///   to (0, 0.536494, 0.42705).
#[test]
fn fk_matches_hand_derived_poses() {
    let arm = PoeArm::vx300s();
    let cases = [
        (
            [0.0, -FRAC_PI_2, 0.0, 0.0, 0.0, 0.0],
            Vector3::new(-0.3, 0.0, 0.663544),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -FRAC_PI_2),
        ),
        (
            [0.0, 0.0, FRAC_PI_2, 0.0, 0.0, 0.0],
            Vector3::new(0.05955, 0.0, -0.049894),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2),
        ),
        (
            [FRAC_PI_2, 0.0, 0.0, 0.0, 0.0, 0.0],
            Vector3::new(0.0, 0.536494, 0.42705),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
        ),
    ];
    for (joints, position, rotation) in cases {
        let t = arm.forward(&joints);
        for i in 0..3 {
            assert_close(
                t.translation.vector[i],
                position[i],
                1e-12,
                &format!("{joints:?}"),
            );
        }
        assert!(t.rotation.angle_to(&rotation) < 1e-12, "{joints:?}");
    }
    // Rolling the forearm or the wrist about the arm's own x axis does not move the
    // end effector at zero joints (both axes pass through it, at height 0.42705).
    for joints in [
        [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, -2.0],
    ] {
        let p = arm.forward(&joints).translation.vector;
        assert!((p - Vector3::new(0.536494, 0.0, 0.42705)).norm() < 1e-12);
    }
}

#[test]
fn twist_exponential_is_rigid_and_handles_prismatic_axes() {
    let screw = ScrewAxis::new([0.0, 0.6, 0.8], [0.1, -0.2, 0.15]);
    let t = exp_twist(&screw, 1.234);
    let r = t.fixed_view::<3, 3>(0, 0).into_owned();
    assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-14);
    assert_close(r.determinant(), 1.0, 1e-14, "det");
    // A full turn is the identity.
    let full = exp_twist(&ScrewAxis::new([0.0, 0.0, 1.0], [0.0, -0.5, 0.0]), 2.0 * PI);
    assert!((full - Matrix4::identity()).norm() < 1e-14);
    // Prismatic: ω = 0 translates by v θ.
    let p = exp_twist(&ScrewAxis::new([0.0; 3], [0.0, 0.0, 1.0]), 0.3);
    assert_eq!(
        p.fixed_view::<3, 1>(0, 3).into_owned(),
        Vector3::new(0.0, 0.0, 0.3)
    );
    assert_eq!(
        p.fixed_view::<3, 3>(0, 0).into_owned(),
        nalgebra::Matrix3::identity()
    );
}

fn qpos_with(left: [f32; 6], right: [f32; 6]) -> Vec<f32> {
    let mut q = left.to_vec();
    q.push(0.5);
    q.extend_from_slice(&right);
    q.push(0.5);
    q
}

#[test]
fn aloha_arms_face_each_other() {
    let arms = Bimanual::aloha();
    let q = qpos_with([0.0; 6], [0.0; 6]);
    let left = arms.end_effector(&q, ArmSide::Left).unwrap();
    let right = arms.end_effector(&q, ArmSide::Right).unwrap();
    // Left base at x = −0.35 reaching +x; right base at +0.35 turned by π, reaching −x.
    assert!((left.translation.vector - Vector3::new(0.186494, 0.0, 0.42705)).norm() < 1e-12);
    assert!((right.translation.vector - Vector3::new(-0.186494, 0.0, 0.42705)).norm() < 1e-12);
    assert!(left.rotation.angle() < 1e-12);
    assert_close(right.rotation.angle(), PI, 1e-12, "right arm yaw");
    // The right arm's waist turns about world z too: +π/2 moves its hand towards −y.
    let q = qpos_with([0.0; 6], [FRAC_PI_2 as f32, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let right = arms.end_effector(&q, ArmSide::Right).unwrap();
    assert!((right.translation.vector - Vector3::new(0.35, -0.536494, 0.42705)).norm() < 1e-7);
}

#[test]
fn bad_qpos_is_an_error() {
    let arms = Bimanual::aloha();
    assert_eq!(
        arms.end_effector(&[0.0; 13], ArmSide::Left),
        Err(GeometryError::QposLength { got: 13, want: 14 })
    );
    let mut q = vec![0.0; 14];
    q[9] = f32::NAN;
    assert!(
        arms.end_effector(&q, ArmSide::Left).is_ok(),
        "left arm ignores the right's joints"
    );
    assert_eq!(
        arms.end_effector(&q, ArmSide::Right),
        Err(GeometryError::NonFinite { what: "qpos" })
    );
}

fn test_camera(world_from_camera: Isometry3<f64>) -> PinholeCamera {
    PinholeCamera {
        name: "test".into(),
        width: 640,
        height: 480,
        fx: 300.0,
        fy: 290.0,
        cx: 330.0,
        cy: 250.0,
        world_from_camera,
    }
}

#[test]
fn projection_of_hand_computed_points() {
    let cam = test_camera(Isometry3::identity());
    // On the optical axis: the principal point.
    let p = cam.project_camera(&Point3::new(0.0, 0.0, 2.5)).unwrap();
    assert_eq!(p.uv, Vec2::new(330.0 / 640.0, 250.0 / 480.0));
    assert_eq!(p.depth, 2.5);
    // x = z: one focal length right of the principal point.
    let p = cam.project_camera(&Point3::new(0.7, 0.0, 0.7)).unwrap();
    assert_eq!(p.uv, Vec2::new((330.0 + 300.0) / 640.0, 250.0 / 480.0));
    // y = −z/2: half a focal length above.
    let p = cam.project_camera(&Point3::new(0.0, -1.0, 2.0)).unwrap();
    assert_eq!(p.uv, Vec2::new(330.0 / 640.0, (250.0 - 145.0) / 480.0));
    // A posed camera: 1 m above the origin looking down (rotated π about x).
    let down = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 1.0),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
    );
    let cam = test_camera(down);
    let p = cam.project_world(&Point3::new(0.1, 0.2, 0.5)).unwrap();
    // Camera frame: x = 0.1, y = −0.2, z = 0.5.
    assert!((p.uv - Vec2::new((330.0 + 60.0) / 640.0, (250.0 - 116.0) / 480.0)).length() < 1e-6);
    assert!((p.depth - 0.5).abs() < 1e-6);
}

#[test]
fn projection_errors() {
    let cam = test_camera(Isometry3::identity());
    for z in [0.0, -1.0] {
        assert!(matches!(
            cam.project_camera(&Point3::new(0.1, 0.1, z)),
            Err(GeometryError::BehindCamera { ref camera, depth }) if camera == "test" && depth == z
        ));
    }
    assert_eq!(
        cam.project_camera(&Point3::new(f64::NAN, 0.0, 1.0)),
        Err(GeometryError::NonFinite {
            what: "camera-frame point"
        })
    );
    assert_eq!(
        cam.project_world(&Point3::new(0.0, f64::INFINITY, 1.0)),
        Err(GeometryError::NonFinite {
            what: "world point"
        })
    );
    // So close to the camera plane that X/Z overflows.
    assert_eq!(
        cam.project_camera(&Point3::new(1e300, 0.0, 1e-300)),
        Err(GeometryError::NonFinite {
            what: "projected point"
        })
    );
}

#[test]
fn rig_file_and_built_in_agree() {
    let parsed = RigConfig::from_toml_str(ALOHA_RIG_TOML).unwrap();
    assert_eq!(parsed, RigConfig::aloha());
    let on_disk = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/aloha_rig.toml"
    ))
    .unwrap();
    assert_eq!(on_disk, ALOHA_RIG_TOML);
    // Omitted fields keep the defaults.
    assert_eq!(RigConfig::from_toml_str("").unwrap(), RigConfig::aloha());
    let moved =
        RigConfig::from_toml_str("[left_base]\nposition = [-0.4, 0.0, 0.0]\nyaw_deg = 0.0\n")
            .unwrap();
    assert_eq!(moved.left_base.position, [-0.4, 0.0, 0.0]);
    assert_eq!(moved.right_base, RigConfig::aloha().right_base);
    assert_eq!(moved.cameras, RigConfig::aloha().cameras);
}

#[test]
fn aloha_cameras_in_policy_order_with_gym_aloha_intrinsics() {
    let rig = RigConfig::aloha();
    // runtime::observe::ALOHA_CAMERA_NAMES (models cannot depend on runtime).
    let names: Vec<&str> = rig.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(
        names,
        ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
    );
    let want_f = 240.0 / 39f64.to_radians().tan(); // fovy 78° at 480 px
    for c in &rig.cameras {
        assert_eq!((c.width, c.height, c.cx, c.cy), (640, 480, 320.0, 240.0));
        assert_close(c.fy, want_f, 1e-4, "fy");
        assert_eq!(c.fx, c.fy);
    }
    assert_close(F, want_f, 1e-4, "F");
}

#[test]
fn bad_rigs_are_errors() {
    let bad = |s: &str| {
        assert!(
            matches!(
                RigConfig::from_toml_str(s),
                Err(GeometryError::BadConfig(_))
            ),
            "{s}"
        )
    };
    bad("wat = 1");
    bad("[left_base]\nposition = [0.0, 0.0]\nyaw_deg = 0.0");
    let camera = |fx: f64, look_at: &str, up: &str, name: &str| {
        format!(
            "[[cameras]]\nname = \"{name}\"\nwidth = 640\nheight = 480\nfx = {fx}\nfy = 300.0\n\
             cx = 320.0\ncy = 240.0\nmount = \"world\"\nposition = [0.0, 0.0, 1.0]\n\
             look_at = {look_at}\nup = {up}\n"
        )
    };
    let ok = camera(300.0, "[0.0, 0.0, 0.0]", "[0.0, 1.0, 0.0]", "a");
    assert_eq!(RigConfig::from_toml_str(&ok).unwrap().cameras.len(), 1);
    bad(&camera(0.0, "[0.0, 0.0, 0.0]", "[0.0, 1.0, 0.0]", "a"));
    bad(&camera(300.0, "[0.0, 0.0, 1.0]", "[0.0, 1.0, 0.0]", "a"));
    bad(&camera(300.0, "[0.0, 0.0, 0.0]", "[0.0, 0.0, 1.0]", "a"));
    bad(&format!("{ok}{ok}"));
    let rig = RigConfig::from_toml_str(&ok).unwrap();
    assert_eq!(
        rig.camera("cam_high", &[0.0; 14]),
        Err(GeometryError::UnknownCamera("cam_high".into()))
    );
}

#[test]
fn end_effectors_at_rest_poses_are_inside_cam_high() {
    let rig = RigConfig::aloha();
    let arms = rig.bimanual();
    let cam = rig.camera("cam_high", &[0.0; 14]).unwrap();
    let poses: [(&str, [f32; 6]); 3] = [
        ("zero (home)", [0.0; 6]),
        ("ALOHA start", [0.0, -0.96, 1.16, 0.0, -0.3, 0.0]),
        ("interbotix sleep", [0.0, -1.80, 1.55, 0.0, 0.8, 0.0]),
    ];
    for (name, joints) in poses {
        let q = qpos_with(joints, joints);
        for side in ArmSide::BOTH {
            let ee = arms.end_effector(&q, side).unwrap();
            let p = cam
                .project_world(&Point3::from(ee.translation.vector))
                .unwrap();
            let inside = (0.0..=1.0).contains(&p.uv.x) && (0.0..=1.0).contains(&p.uv.y);
            assert!(inside, "{name} {side:?}: uv {:?}", p.uv);
            assert!(
                p.depth > 0.3 && p.depth < 1.0,
                "{name} {side:?}: depth {}",
                p.depth
            );
        }
    }
    // The left arm appears left of the right arm in cam_high (image x = world x).
    let q = qpos_with(
        [0.0, -0.96, 1.16, 0.0, -0.3, 0.0],
        [0.0, -0.96, 1.16, 0.0, -0.3, 0.0],
    );
    let u = |side| {
        let ee = arms.end_effector(&q, side).unwrap();
        cam.project_world(&Point3::from(ee.translation.vector))
            .unwrap()
            .uv
            .x
    };
    assert!(u(ArmSide::Left) < 0.5 && u(ArmSide::Right) > 0.5);
}

#[test]
fn wrist_camera_follows_its_gripper() {
    let rig = RigConfig::aloha();
    let arms = rig.bimanual();
    for (name, side) in [
        ("cam_left_wrist", ArmSide::Left),
        ("cam_right_wrist", ArmSide::Right),
    ] {
        for joints in [[0.0f32; 6], [0.3, -0.5, 0.7, 0.2, -0.4, 1.0]] {
            let q = qpos_with(joints, joints);
            let cam = rig.camera(name, &q).unwrap();
            // The wrist camera looks at the end-effector origin: the image centre, at a
            // depth of ‖(−0.10, 0, 0.07)‖.
            let ee = arms.end_effector(&q, side).unwrap();
            let p = cam
                .project_world(&Point3::from(ee.translation.vector))
                .unwrap();
            assert!(
                (p.uv - Vec2::new(0.5, 0.5)).length() < 1e-6,
                "{name} {:?}",
                p.uv
            );
            assert!((f64::from(p.depth) - 0.1f64.hypot(0.07)).abs() < 1e-6);
        }
    }
    // A world camera does not depend on qpos; a wrist camera needs a valid one.
    let high = rig.camera("cam_high", &[]).unwrap();
    assert_eq!(high, rig.camera("cam_high", &[1.0; 14]).unwrap());
    assert!(matches!(
        rig.camera("cam_left_wrist", &[0.0; 3]),
        Err(GeometryError::QposLength { got: 3, .. })
    ));
}

/// An episode whose left waist turns by 0.1 rad per frame.
fn episode(frames: usize) -> Vec<Vec<f32>> {
    (0..frames)
        .map(|k| qpos_with([0.1 * k as f32, -0.96, 1.16, 0.0, -0.3, 0.0], [0.0; 6]))
        .collect()
}

#[test]
fn achieved_trace_projects_future_poses_and_clamps_past_the_end() {
    let rig = RigConfig::aloha();
    let arms = rig.bimanual();
    let frames = episode(5);
    let cam = rig.camera("cam_high", &frames[1]).unwrap();
    let mut tau = vec![TracePoint {
        uv: Vec2::ZERO,
        depth: 0.0,
        rotation: Quat::IDENTITY,
    }];
    let horizon = Horizon {
        points: 3,
        stride: 2,
    };
    achieved_trace(
        &rig,
        "cam_high",
        ArmSide::Left,
        |k| &frames[k],
        5,
        1,
        horizon,
        &mut tau,
    )
    .unwrap();
    // Frames 1 + 2, 1 + 4 → last (4), 1 + 6 → last (4).
    assert_eq!(tau.len(), 3);
    for (point, k) in tau.iter().zip([3, 4, 4]) {
        let ee = arms.end_effector(&frames[k], ArmSide::Left).unwrap();
        let want = cam
            .project_world(&Point3::from(ee.translation.vector))
            .unwrap();
        assert_eq!(point.uv, want.uv);
        assert_eq!(point.depth, want.depth);
    }
    assert_eq!(tau[1], tau[2]);
    assert_ne!(tau[0], tau[1]);
}

#[test]
fn achieved_trace_rotation_is_in_the_camera_frame() {
    let rig = RigConfig::aloha();
    let frames = [qpos_with([0.0; 6], [0.0; 6])];
    let mut tau = Vec::new();
    let one = Horizon {
        points: 1,
        stride: 1,
    };
    achieved_trace(
        &rig,
        "cam_high",
        ArmSide::Left,
        |k| &frames[k],
        1,
        0,
        one,
        &mut tau,
    )
    .unwrap();
    // Left end effector at zero joints: world-aligned; cam_high is turned by π about x.
    let want = Quat::from_rotation_x(std::f32::consts::PI);
    assert!(
        tau[0].rotation.dot(want).abs() > 1.0 - 1e-6,
        "{:?}",
        tau[0].rotation
    );
    // Its position: world (0.186494, 0, 0.42705) at depth 1 − 0.42705 in cam_high.
    let z = 1.0 - 0.42705;
    assert!((f64::from(tau[0].depth) - z).abs() < 1e-6);
    assert!((f64::from(tau[0].uv.x) - (320.0 + F * 0.186494 / z) / 640.0).abs() < 1e-6);
    assert!((f64::from(tau[0].uv.y) - 0.5).abs() < 1e-6);
}

#[test]
fn achieved_trace_errors_leave_out_empty() {
    let rig = RigConfig::aloha();
    let frames = episode(4);
    let q = |k: usize| frames[k].as_slice();
    let mut tau = Vec::new();
    let run = |len, t, horizon, camera: &str, tau: &mut Vec<TracePoint>| {
        tau.push(TracePoint {
            uv: Vec2::ONE,
            depth: 1.0,
            rotation: Quat::IDENTITY,
        });
        let r = achieved_trace(&rig, camera, ArmSide::Left, q, len, t, horizon, tau);
        assert!(tau.is_empty(), "{r:?}");
        r
    };
    let seed = Horizon::SEED;
    assert_eq!(
        run(0, 0, seed, "cam_high", &mut tau),
        Err(GeometryError::EmptyTrajectory)
    );
    let none = Horizon {
        points: 0,
        stride: 10,
    };
    assert_eq!(
        run(4, 0, none, "cam_high", &mut tau),
        Err(GeometryError::EmptyTrajectory)
    );
    let still = Horizon {
        points: 3,
        stride: 0,
    };
    assert_eq!(
        run(4, 0, still, "cam_high", &mut tau),
        Err(GeometryError::ZeroStride)
    );
    assert_eq!(
        run(4, 4, seed, "cam_high", &mut tau),
        Err(GeometryError::FrameOutOfRange { t: 4, len: 4 })
    );
    assert_eq!(
        run(4, 0, seed, "cam_top", &mut tau),
        Err(GeometryError::UnknownCamera("cam_top".into()))
    );
    assert_eq!((Horizon::SEED.points, Horizon::SEED.stride), (10, 10));
}
