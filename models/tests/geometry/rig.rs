//! The ALOHA rig: config file, cameras, where the hands appear.

use super::*;
use models::geometry::CameraMount;

#[test]
fn the_bench_rig_file_gives_the_built_in_layout() {
    let rig = RigConfig::aloha();
    assert_eq!(
        rig,
        RigConfig::from_rig(midmoe_rig::Rig::aloha_bench()).unwrap()
    );
    // The numbers the fixtures' oracle was made with (rig/aloha-bench.toml).
    assert_eq!(rig.left_base.position, [-0.35, 0.0, 0.0]);
    assert_eq!(rig.left_base.yaw_deg, 0.0);
    assert_eq!(rig.right_base.position, [0.35, 0.0, 0.0]);
    assert_eq!(rig.right_base.yaw_deg, 180.0);
    let low = rig.camera_config("cam_low").unwrap();
    assert_eq!(low.mount, CameraMount::World);
    assert_eq!(
        (low.position, low.look_at, low.up),
        ([0.0, -0.45, 0.10], [0.0, 0.0, 0.25], [0.0, 0.0, 1.0])
    );
    let wrist = rig.camera_config("cam_right_wrist").unwrap();
    assert_eq!(wrist.mount, CameraMount::RightWrist);
    assert_eq!(
        (wrist.position, wrist.look_at, wrist.up),
        ([-0.10, 0.0, 0.07], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    );
    // The simulated rig has no camera geometry: refused by name.
    let error = RigConfig::from_rig(midmoe_rig::Rig::aloha_sim()).unwrap_err();
    assert!(error.to_string().contains("no geometry"), "{error}");
    // A path override keeps what it leaves out.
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
    // The rig's camera order.
    let names: Vec<&str> = rig.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, midmoe_rig::Rig::aloha_bench().camera_names());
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
        (
            "ALOHA start (ACT START_ARM_POSE)",
            [0.0, -0.96, 1.16, 0.0, -0.3, 0.0],
        ),
        ("vx300s sleep", [0.0, -1.85, 1.55, 0.0, 0.8, 0.0]),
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
    // cam_low sees both hands at the start pose.
    let low = rig.camera("cam_low", &[0.0; 14]).unwrap();
    let start = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0];
    for side in ArmSide::BOTH {
        let ee = arms.end_effector(&qpos_with(start, start), side).unwrap();
        let p = low
            .project_world(&Point3::from(ee.translation.vector))
            .unwrap();
        let inside = (0.0..=1.0).contains(&p.uv.x) && (0.0..=1.0).contains(&p.uv.y);
        assert!(inside, "cam_low {side:?}: uv {:?}", p.uv);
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

#[test]
fn rig_round_trips_through_toml() {
    let rig = RigConfig::aloha();
    let text = toml::to_string(&rig).unwrap();
    assert_eq!(RigConfig::from_toml_str(&text).unwrap(), rig);
}

#[test]
fn cameras_by_index() {
    let rig = RigConfig::aloha();
    assert_eq!(rig.camera_name(0), Ok("cam_high"));
    assert_eq!(rig.camera_name(3), Ok("cam_right_wrist"));
    assert_eq!(
        rig.camera_name(4),
        Err(GeometryError::UnknownCamera("#4".into()))
    );
}
