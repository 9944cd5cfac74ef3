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

#[test]
fn lambdas() {
    let p = Lambdas::paper();
    let table = [
        (Kind::Bbox2d, 4.0),
        (Kind::Grasp, 1.0),
        (Kind::Trace2d, 2.0),
        (Kind::TraceDepth, 2.0),
        (Kind::TracePose, 1.0),
        (Kind::Bbox3d, 1.0),
        (Kind::Keypoints, 1.0),
        (Kind::Language, 1.0),
    ];
    for (kind, l) in table {
        assert_eq!(p.get(kind), l, "{kind:?}");
        assert_eq!(Lambdas::uniform().get(kind), 1.0);
    }
    let s = Lambdas::scale(&[
        (Kind::Bbox2d, 0.5),
        (Kind::Trace2d, 0.25),
        (Kind::Bbox2d, 0.2),
    ])
    .unwrap();
    assert_eq!(
        (
            s.get(Kind::Bbox2d),
            s.get(Kind::Trace2d),
            s.get(Kind::Grasp)
        ),
        (2.0, 4.0, 1.0)
    );
    for bad in [0.0, -1.0, f32::NAN, f32::INFINITY, 1e-40] {
        assert!(
            matches!(
                Lambdas::scale(&[(Kind::Grasp, bad)]),
                Err(MetricError::NonPositiveMax { .. })
            ),
            "{bad}"
        );
    }
    assert_eq!(
        Lambdas::from_choice(LambdaChoice::Paper, &[]).unwrap(),
        Lambdas::paper()
    );
    assert_eq!(
        Lambdas::from_choice(LambdaChoice::Scale, &[(Kind::Grasp, 0.5)])
            .unwrap()
            .get(Kind::Grasp),
        2.0
    );
    assert_eq!("uniform".parse::<LambdaChoice>(), Ok(LambdaChoice::Uniform));
    assert!("Paper".parse::<LambdaChoice>().is_err());
    assert_eq!(
        serde_json::to_string(&LambdaChoice::Scale).unwrap(),
        "\"scale\""
    );
}

#[test]
fn weights_by_hand() {
    let a = [(Kind::Bbox2d, 0.1), (Kind::Trace2d, 0.2)];
    // paper: (4·0.1 + 2·0.2) / 2 = 0.4.
    let w = self_consistency_weight(&a, &Lambdas::paper()).unwrap();
    assert!(close(w, (-0.4f32).exp(), 1e-7), "{w}");
    // uniform: 0.3 / 2.
    let w = self_consistency_weight(&a, &Lambdas::uniform()).unwrap();
    assert!(close(w, (-0.15f32).exp(), 1e-7));
    // scale with maxima 0.5 and 0.25: λ = 2, 4 → (0.2 + 0.8) / 2.
    let l = Lambdas::scale(&[(Kind::Bbox2d, 0.5), (Kind::Trace2d, 0.25)]).unwrap();
    assert!(close(
        self_consistency_weight(&a, &l).unwrap(),
        (-0.5f32).exp(),
        1e-7
    ));
    // Perfect adherence: exactly 1; any imperfection: below 1; huge: still positive.
    let p = Lambdas::paper();
    assert_eq!(
        self_consistency_weight(&[(Kind::Grasp, 0.0)], &p).unwrap(),
        1.0
    );
    assert!(self_consistency_weight(&[(Kind::Grasp, 1e-12)], &p).unwrap() < 1.0);
    assert!(self_consistency_weight(&[(Kind::Bbox2d, 1e30)], &p).unwrap() > 0.0);

    assert_eq!(
        self_consistency_weight(&[], &p),
        Err(MetricError::NoSamples)
    );
    assert!(matches!(
        self_consistency_weight(&[(Kind::Grasp, -0.1)], &p),
        Err(MetricError::Negative { .. })
    ));
    assert!(matches!(
        self_consistency_weight(&[(Kind::Grasp, f32::NAN)], &p),
        Err(MetricError::NonFinite { .. })
    ));
}

fn kinds() -> impl Strategy<Value = Kind> {
    prop::sample::select(vec![
        Kind::Bbox2d,
        Kind::Grasp,
        Kind::Trace2d,
        Kind::TraceDepth,
    ])
}

fn adherences() -> impl Strategy<Value = Vec<(Kind, f32)>> {
    prop::collection::vec(
        (kinds(), prop_oneof![Just(0.0f32), 0.0f32..2.0, 0.0f32..1e4]),
        1..6,
    )
}

proptest! {
    #[test]
    fn weight_is_in_unit_interval_and_one_iff_perfect(a in adherences()) {
        for lambdas in [Lambdas::paper(), Lambdas::uniform()] {
            let w = self_consistency_weight(&a, &lambdas).unwrap();
            prop_assert!(w > 0.0 && w <= 1.0, "{w}");
            prop_assert_eq!(w == 1.0, a.iter().all(|(_, x)| *x == 0.0));
        }
    }

    #[test]
    fn weight_decreases_as_adherence_grows(
        a in adherences(),
        index in any::<prop::sample::Index>(),
        grow in 0.0f32..5.0,
    ) {
        let lambdas = Lambdas::paper();
        let before = self_consistency_weight(&a, &lambdas).unwrap();
        let mut b = a.clone();
        let i = index.index(b.len());
        b[i].1 += grow;
        let after = self_consistency_weight(&b, &lambdas).unwrap();
        prop_assert!(after <= before, "{before} → {after}");
        // Strictly, whenever the change is visible in f32.
        let step = f64::from(lambdas.get(b[i].0)) * f64::from(b[i].1 - a[i].1) / a.len() as f64;
        if step > 1e-5 && before > 1e-30 {
            prop_assert!(after < before, "{before} → {after} (step {step})");
        }
    }

    #[test]
    fn sensitivity_score_is_the_arithmetic_mean(xs in prop::collection::vec(0.0f32..10.0, 1..200)) {
        let mut ss = SensitivityScore::new(Kind::Trace2d);
        for &x in &xs {
            ss.add(x).unwrap();
        }
        let mean = xs.iter().map(|&x| f64::from(x)).sum::<f64>() / xs.len() as f64;
        prop_assert_eq!(ss.count(), xs.len() as u64);
        prop_assert!((ss.score().unwrap() - mean).abs() <= 1e-12 * mean.max(1.0));
    }

    #[test]
    fn robustness_of_identical_performance_is_one(p in 1e-6f64..1e6, m in 1usize..20) {
        prop_assert_eq!(robustness_index(p, &vec![p; m]).unwrap(), 1.0);
    }
}

#[test]
fn sensitivity_score() {
    let mut ss = SensitivityScore::new(Kind::Bbox2d);
    assert_eq!(ss.score(), Err(MetricError::NoSamples));
    for a in [0.1, 0.2, 0.6] {
        ss.add(a).unwrap();
    }
    assert!((ss.score().unwrap() - 0.3).abs() < 1e-7);
    assert_eq!((ss.count(), ss.kind()), (3, Kind::Bbox2d));
    assert!(ss.add(-0.1).is_err() && ss.add(f32::INFINITY).is_err());
    assert_eq!(ss.count(), 3, "rejected values are not counted");
    // A long constant stream stays exact (no growing sum).
    let mut ss = SensitivityScore::new(Kind::Grasp);
    for _ in 0..1_000_000 {
        ss.add(0.1).unwrap();
    }
    assert_eq!(ss.score().unwrap(), f64::from(0.1f32));
}

#[test]
fn robustness_index_by_hand() {
    // Ratios 0.5, 1, 1.5.
    assert!((robustness_index(0.8, &[0.4, 0.8, 1.2]).unwrap() - 1.0).abs() < 1e-12);
    // Ratios 0.5, 0.75.
    assert!((robustness_index(0.8, &[0.4, 0.6]).unwrap() - 0.625).abs() < 1e-12);
    assert_eq!(
        robustness_index(0.0, &[0.5]),
        Err(MetricError::NonPositiveBaseline(0.0))
    );
    assert!(robustness_index(f64::NAN, &[0.5]).is_err());
    assert_eq!(robustness_index(0.5, &[]), Err(MetricError::NoSamples));
    assert!(matches!(
        robustness_index(0.5, &[-0.1]),
        Err(MetricError::Negative { .. })
    ));
}

#[test]
fn action_error_performance() {
    let mut p = ActionErrorPerformance::new();
    assert_eq!(p.value(), Err(MetricError::NoSamples));
    p.add(&[1.0, 2.0], &[1.0, 4.0]).unwrap(); // squared errors 0, 4
    p.add(&[0.0, 0.0], &[1.0, 1.0]).unwrap(); // 1, 1
    // MSE = 6 / 4 = 1.5 → P = 1 / 2.5.
    assert!((p.mean_squared_error().unwrap() - 1.5).abs() < 1e-12);
    assert!((Performance::value(&p).unwrap() - 0.4).abs() < 1e-12);
    assert_eq!(p.name(), "action_error");
    assert_eq!(
        p.add(&[1.0], &[1.0, 2.0]),
        Err(MetricError::ActionLength {
            predicted: 1,
            recorded: 2
        })
    );
    assert!(p.add(&[], &[]).is_err());
    assert!(p.add(&[f32::NAN], &[0.0]).is_err());
    let mut perfect = ActionErrorPerformance::new();
    perfect.add(&[0.3; 14], &[0.3; 14]).unwrap();
    assert_eq!(perfect.value().unwrap(), 1.0);
}

#[test]
fn task_success_performance() {
    let mut p = TaskSuccessPerformance::new();
    assert_eq!(p.value(), Err(MetricError::NoSamples));
    let target = Point3::new(0.0, 0.1, 0.05);
    assert!(
        p.add_reached(&Point3::new(0.0, 0.12, 0.05), &target, 0.03)
            .unwrap()
    );
    assert!(
        !p.add_reached(&Point3::new(0.0, 0.2, 0.05), &target, 0.03)
            .unwrap()
    );
    p.add_episode(false);
    p.add_episode(false);
    assert_eq!((p.successes(), p.episodes()), (1, 4));
    assert_eq!(Performance::value(&p).unwrap(), 0.25);
    assert!(p.add_reached(&target, &target, -1.0).is_err());
    let mut never = TaskSuccessPerformance::new();
    never.add_episode(false);
    assert_eq!(never.value().unwrap(), SUCCESS_FLOOR);
    // RI stays defined when the baseline never succeeds.
    assert_eq!(
        robustness_index(never.value().unwrap(), &[SUCCESS_FLOOR]).unwrap(),
        1.0
    );
}
