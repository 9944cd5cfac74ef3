//! The achieved trajectory τ.

use super::*;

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
