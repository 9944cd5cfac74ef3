//! models::metrics against hand-computed cases (normalised image coordinates), degenerate
//! inputs, and properties of the weights, the Sensitivity Score and the Robustness Index.

use glam::{Quat, Vec2, Vec3};
use models::config::RepresentationKind as Kind;
use models::geometry::{GeometryError, PinholeCamera, TracePoint};
use models::metrics::{
    ActionErrorPerformance, LambdaChoice, Lambdas, MetricError, Performance, SEED_LAMBDA_DEPTH,
    SUCCESS_FLOOR, SensitivityScore, TaskSuccessPerformance, adherence, bbox2d_adherence,
    grasp_adherence, quat_distance, robustness_index, self_consistency_weight,
    trace_depth_adherence, trace_pose_adherence, trace2d_adherence,
};
use models::representation::{
    BoundingBox2D, BoundingBox3D, GraspPlan, Representation, TraceDepthAware, TracePoseAware,
    TrajectoryTrace2D,
};
use nalgebra::{Isometry3, Point3};
use proptest::prelude::*;

#[path = "metrics/sensitivity.rs"]
mod sensitivity;
#[path = "metrics/weights.rs"]
mod weights;

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

fn pt(u: f32, v: f32) -> TracePoint {
    TracePoint {
        uv: Vec2::new(u, v),
        depth: 1.0,
        rotation: Quat::IDENTITY,
    }
}

/// 200×100 px, fx 100, fy 50, principal point at the centre, at the world origin.
fn camera() -> PinholeCamera {
    PinholeCamera {
        name: "expert".into(),
        width: 200,
        height: 100,
        fx: 100.0,
        fy: 50.0,
        cx: 100.0,
        cy: 50.0,
        world_from_camera: Isometry3::identity(),
    }
}

#[test]
fn quaternion_distance() {
    let q = Quat::from_rotation_y(0.8);
    assert_eq!(quat_distance(q, q), 0.0);
    assert_eq!(quat_distance(q, -q), 0.0);
    assert_eq!(quat_distance(Quat::IDENTITY, -Quat::IDENTITY), 0.0);
    // A rotation by θ is at ⟨q1, q2⟩ = cos(θ/2), so d_q = θ/2.
    assert!(close(
        quat_distance(Quat::IDENTITY, Quat::from_rotation_z(1.0)),
        0.5,
        1e-6
    ));
    assert!(close(
        quat_distance(Quat::IDENTITY, -Quat::from_rotation_z(1.0)),
        0.5,
        1e-6
    ));
    // Half a turn: orthogonal quaternions, the largest distance π/2.
    // Not quite unit (as an f32 round trip leaves them): still exactly 0 to itself.
    let nearly = Quat::from_xyzw(0.3, -0.5, 0.1, 0.806);
    assert_eq!(quat_distance(nearly, nearly), 0.0);
    assert_eq!(quat_distance(nearly, nearly * 2.0), 0.0);
    let half = Quat::from_rotation_x(std::f32::consts::PI);
    assert!(close(
        quat_distance(Quat::IDENTITY, half),
        std::f32::consts::FRAC_PI_2,
        1e-6
    ));
    // Matches arccos(|⟨a,b⟩|) away from 0.
    let (a, b) = (Quat::from_rotation_x(0.3), Quat::from_rotation_y(-1.1));
    assert!(close(quat_distance(a, b), a.dot(b).abs().acos(), 1e-6));
}

fn unit_box() -> BoundingBox2D {
    BoundingBox2D {
        min: Vec2::new(0.2, 0.3),
        max: Vec2::new(0.6, 0.7),
    }
}

#[test]
fn bbox_adherence() {
    let b = unit_box();
    // (0.5, 0.5): nearest corners (0.6, 0.3) and (0.6, 0.7) at √(0.1² + 0.2²);
    // (0.9, 0.7): (0.6, 0.7) at 0.3. The minimum is √0.05.
    let tau = [pt(0.5, 0.5), pt(0.9, 0.7)];
    assert!(close(
        bbox2d_adherence(&b, &tau).unwrap(),
        0.05f32.sqrt(),
        1e-6
    ));
    // A point inside the box far from the corners is not at 0 (corner distance).
    assert!(bbox2d_adherence(&b, &[pt(0.4, 0.5)]).unwrap() > 0.2);
    // A corner on τ: 0, for each of the four corners.
    for corner in [(0.2, 0.3), (0.2, 0.7), (0.6, 0.3), (0.6, 0.7)] {
        let tau = [pt(0.0, 0.0), pt(corner.0, corner.1)];
        assert_eq!(bbox2d_adherence(&b, &tau).unwrap(), 0.0, "{corner:?}");
    }
    assert_eq!(bbox2d_adherence(&b, &[]), Err(MetricError::EmptyTrajectory));
    assert!(matches!(
        bbox2d_adherence(&b, &[pt(f32::NAN, 0.0)]),
        Err(MetricError::NonFinite { .. })
    ));
}

fn grasp(rotation: Quat) -> GraspPlan {
    // Centroid 1 m in front of the camera → (0.5, 0.5); centroid + offset = (0.2, −0.4, 1)
    // → (100 + 100·0.2, 50 − 50·0.4) px = (120, 30) px = (0.6, 0.3).
    GraspPlan {
        centroid: Vec3::new(0.0, 0.0, 1.0),
        offset: Vec3::new(0.2, -0.4, 0.0),
        rotation,
    }
}

#[test]
fn grasp_adherence_with_offset_and_orientation() {
    let cam = camera();
    let g = grasp(Quat::IDENTITY);
    let mut on_target_but_turned = pt(0.6, 0.3);
    on_target_but_turned.rotation = Quat::from_rotation_z(1.0); // d_q = 0.5
    let off_target_aligned = pt(0.6, 0.4); // 0.1 away, d_q = 0
    // min(0 + 0.1·0.5, 0.1 + 0) = 0.05.
    let tau = [off_target_aligned, on_target_but_turned];
    assert!(close(grasp_adherence(&g, &cam, &tau).unwrap(), 0.05, 1e-6));
    // The centroid alone (0.5, 0.5) is not the target: the offset counts.
    assert!(close(
        grasp_adherence(&g, &cam, &[pt(0.5, 0.5)]).unwrap(),
        0.2236068,
        1e-6
    ));
    // −q is the same orientation.
    let g_neg = grasp(-Quat::from_rotation_z(1.0));
    assert!(close(
        grasp_adherence(&g_neg, &cam, &[on_target_but_turned]).unwrap(),
        0.0,
        1e-6
    ));
    // Position and orientation add per point, then the minimum is taken over τ: a point
    // with a worse position but a better orientation can win.
    let mut a = pt(0.6, 0.3);
    a.rotation = Quat::from_rotation_x(2.0); // 0 + 0.1
    let b = pt(0.6, 0.35); // 0.05 + 0
    assert!(close(
        grasp_adherence(&g, &cam, &[a, b]).unwrap(),
        0.05,
        1e-6
    ));

    assert_eq!(
        grasp_adherence(&g, &cam, &[]),
        Err(MetricError::EmptyTrajectory)
    );
    let behind = GraspPlan {
        offset: Vec3::new(0.0, 0.0, -2.0),
        ..g
    };
    assert!(matches!(
        grasp_adherence(&behind, &cam, &[pt(0.5, 0.5)]),
        Err(MetricError::Geometry(GeometryError::BehindCamera { .. }))
    ));
}

fn trace_points() -> [Vec2; 10] {
    std::array::from_fn(|i| Vec2::new(0.05 + 0.09 * i as f32, 0.8 - 0.07 * i as f32))
}

/// τ equal to the trace except the first five points, moved by (0.03, 0.04) (0.05 away).
fn tau_near(points: &[Vec2; 10], depth: f32) -> Vec<TracePoint> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| TracePoint {
            uv: if i < 5 {
                *p + Vec2::new(0.03, 0.04)
            } else {
                *p
            },
            depth,
            rotation: Quat::IDENTITY,
        })
        .collect()
}

#[test]
fn trace2d_adherence_is_the_mean_distance() {
    let t = TrajectoryTrace2D {
        points: trace_points(),
    };
    let tau = tau_near(&t.points, 1.0);
    // (5 · 0.05 + 5 · 0) / 10.
    assert!(close(trace2d_adherence(&t, &tau).unwrap(), 0.025, 1e-6));
    let exact: Vec<TracePoint> = t.points.iter().map(|p| pt(p.x, p.y)).collect();
    assert_eq!(trace2d_adherence(&t, &exact).unwrap(), 0.0);
    assert_eq!(
        trace2d_adherence(&t, &tau[..9]),
        Err(MetricError::LengthMismatch {
            expert: 10,
            achieved: 9
        })
    );
    assert_eq!(
        trace2d_adherence(&t, &[]),
        Err(MetricError::EmptyTrajectory)
    );
}

#[test]
fn trace_depth_adherence_adds_lambda_times_depth_error() {
    let t = TraceDepthAware {
        points: trace_points(),
        depth: std::array::from_fn(|i| 0.5 + 0.01 * i as f32),
    };
    // Every achieved depth 0.2 m deeper than planned.
    let mut tau = tau_near(&t.points, 0.0);
    for (a, d) in tau.iter_mut().zip(t.depth) {
        a.depth = d + 0.2;
    }
    // (1/10) Σ (‖Δp‖ + λ·0.2) = 0.025 + 0.2 λ.
    for lambda in [0.0, 0.5, 2.0] {
        let got = trace_depth_adherence(&t, &tau, lambda).unwrap();
        assert!(close(got, 0.025 + 0.2 * lambda, 1e-6), "λ {lambda}: {got}");
    }
    let seed = trace_depth_adherence(&t, &tau, SEED_LAMBDA_DEPTH).unwrap();
    assert!(close(seed, 0.025 + 0.2 * SEED_LAMBDA_DEPTH, 1e-6));
    // Only the depth term is weighted: depth error alone, λ = 3 → 0.6.
    let mut exact: Vec<TracePoint> = t.points.iter().map(|p| pt(p.x, p.y)).collect();
    for (a, d) in exact.iter_mut().zip(t.depth) {
        a.depth = d - 0.2;
    }
    assert!(close(
        trace_depth_adherence(&t, &exact, 3.0).unwrap(),
        0.6,
        1e-5
    ));
    assert!(matches!(
        trace_depth_adherence(&t, &tau, -1.0),
        Err(MetricError::Negative { .. })
    ));
    assert!(matches!(
        trace_depth_adherence(&t, &tau[..3], 1.0),
        Err(MetricError::LengthMismatch {
            expert: 10,
            achieved: 3
        })
    ));
    assert_eq!(
        trace_depth_adherence(&t, &[], 1.0),
        Err(MetricError::EmptyTrajectory)
    );
}

#[test]
fn trace_pose_adherence_adds_the_orientation_term() {
    let t = TracePoseAware {
        points: trace_points(),
        rotations: [Quat::from_rotation_z(0.4); 10], // d_q = 0.2 to the identity
    };
    let tau: Vec<TracePoint> = t.points.iter().map(|p| pt(p.x, p.y)).collect();
    // (1/10) Σ (0 + 0.1 · 0.2).
    assert!(close(trace_pose_adherence(&t, &tau).unwrap(), 0.02, 1e-6));
}

#[test]
fn dispatch_by_representation() {
    let cam = camera();
    let tau = [pt(0.6, 0.3)];
    let b = Representation::BoundingBox2D(unit_box());
    assert_eq!(adherence(&b, &cam, &tau, 1.0).unwrap(), Some(0.0));
    let g = Representation::Grasp(grasp(Quat::IDENTITY));
    assert_eq!(
        adherence(&g, &cam, &tau, 1.0).unwrap(),
        Some(grasp_adherence(&grasp(Quat::IDENTITY), &cam, &tau).unwrap())
    );
    let b3 = Representation::BoundingBox3D(BoundingBox3D {
        center: Vec3::ZERO,
        size: Vec3::ONE,
        yaw: 0.0,
    });
    assert_eq!(adherence(&b3, &cam, &tau, 1.0), Ok(None));
    for kind in [Kind::Keypoints, Kind::Language] {
        let rep = Representation::decode(kind, &vec![0.0; kind.out_dim()], 1.0, 1.0).unwrap();
        assert_eq!(adherence(&rep, &cam, &tau, 1.0), Ok(None), "{kind:?}");
    }
    // A trace decoded with width = height = 1 is in normalised coordinates: raw 0 → 0.5.
    let trace = Representation::decode(Kind::Trace2d, &[0.0; 20], 1.0, 1.0).unwrap();
    let centre = vec![pt(0.5, 0.5); 10];
    assert_eq!(adherence(&trace, &cam, &centre, 1.0).unwrap(), Some(0.0));
    assert!(matches!(
        adherence(&trace, &cam, &centre[..4], 1.0),
        Err(MetricError::LengthMismatch { .. })
    ));
}

fn unit_quat() -> impl Strategy<Value = Quat> {
    (prop::array::uniform3(-1.0f32..1.0), -3.2f32..3.2).prop_filter_map(
        "axis too short",
        |(axis, angle)| {
            let axis = Vec3::from_array(axis);
            (axis.length() > 1e-3).then(|| Quat::from_axis_angle(axis.normalize(), angle))
        },
    )
}

proptest! {
    #[test]
    fn quat_distance_is_a_symmetric_sign_blind_angle(a in unit_quat(), b in unit_quat()) {
        let d = quat_distance(a, b);
        prop_assert!((0.0..=std::f32::consts::FRAC_PI_2 + 1e-6).contains(&d), "{d}");
        prop_assert_eq!(d, quat_distance(b, a));
        prop_assert!(close(d, quat_distance(-a, b), 1e-6));
        prop_assert!(close(d, quat_distance(a, -b), 1e-6));
        prop_assert_eq!(quat_distance(a, a), 0.0);
        // arccos(|⟨a,b⟩|) where arccos is well conditioned.
        let dot = a.dot(b).abs();
        if dot < 0.99 {
            prop_assert!(close(d, dot.acos(), 1e-4), "{d} vs {}", dot.acos());
        }
    }
}
