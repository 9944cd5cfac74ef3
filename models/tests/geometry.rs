//! models::geometry: PoE forward kinematics against modern_robotics goldens and hand
//! derivations, the ALOHA rig, pinhole projection and the achieved trajectory τ.

use std::f64::consts::{FRAC_PI_2, PI};

use glam::{Quat, Vec2};
use models::geometry::{
    ArmSide, Bimanual, GeometryError, Horizon, PinholeCamera, PoeArm, RigConfig, ScrewAxis,
    TracePoint, achieved_trace, exp_twist,
};
use nalgebra::{Isometry3, Matrix4, Point3, Translation3, UnitQuaternion, Vector3};

#[path = "geometry/camera.rs"]
mod camera;
#[path = "geometry/rig.rs"]
mod rig;
#[path = "geometry/trace.rs"]
mod trace;

/// The ALOHA cameras' focal length (fovy 78° at 480 px).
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

proptest::proptest! {
    /// The waist turns the whole arm about the base's z axis: T(w, θ2..6) = Rz(w) T(0, θ2..6).
    /// And every pose is rigid (orthonormal rotation with determinant 1).
    #[test]
    fn waist_rotates_the_whole_arm(
        w in -PI..PI,
        rest in proptest::array::uniform5(-PI..PI),
    ) {
        let arm = PoeArm::vx300s();
        let turned = [w, rest[0], rest[1], rest[2], rest[3], rest[4]];
        let straight = [0.0, rest[0], rest[1], rest[2], rest[3], rest[4]];
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), w);
        let want = Isometry3::from_parts(Translation3::identity(), rz) * arm.forward(&straight);
        let got = arm.forward(&turned);
        proptest::prop_assert!((got.translation.vector - want.translation.vector).norm() < 1e-12);
        proptest::prop_assert!(got.rotation.angle_to(&want.rotation) < 1e-9);
        let t = arm.forward_matrix(&turned);
        let r = t.fixed_view::<3, 3>(0, 0).into_owned();
        proptest::prop_assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-12);
        proptest::prop_assert!((r.determinant() - 1.0).abs() < 1e-12);
    }
}
