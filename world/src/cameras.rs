//! The cameras the world renders: the scene's cameras under the rig's names, in the order
//! the policy takes them (the rig's `[[cameras]]`, each naming the `scene` camera it is).

/// One camera the world renders: the scene's camera and the rig's name for it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneCamera {
    /// The scene's camera (`top`, …).
    pub scene: String,
    /// The rig's name for it (`cam_high`, …).
    pub name: String,
}

/// The cameras of `rig` the world renders, in the policy's order; a rig camera without a
/// `scene` (a real bench's) cannot be simulated.
pub fn scene_cameras(rig: &midmoe_rig::Rig) -> Result<Vec<SceneCamera>, crate::WorldError> {
    rig.cameras()
        .iter()
        .map(|c| match &c.scene {
            Some(scene) => Ok(SceneCamera {
                scene: scene.clone(),
                name: c.name.clone(),
            }),
            None => Err(crate::WorldError::Rig(format!(
                "rig {}: camera {:?} names no scene camera to render (the world simulates a rig such as aloha-sim, whose cameras do)",
                rig.name(),
                c.name
            ))),
        })
        .collect()
}

// Pixel convention (dm_control's `Camera.matrix`, which matches MuJoCo's rendering): u to
// the right, v down, row 0 at the top, integer coordinates at pixel centres, so the image
// spans −0.5 ..= W − 0.5 by −0.5 ..= H − 0.5 and the principal point is ((W−1)/2, (H−1)/2).
// MuJoCo's `fovy` is the full vertical field of view and pixels are square: fx = fy.

use crate::physics::CameraPose;

/// The focal length in pixels of a camera with vertical field of view `fovy_deg` rendered
/// `height` pixels high: (H/2) / tan(fovy/2).
pub fn focal_px(fovy_deg: f64, height: usize) -> f64 {
    (height as f64 / 2.0) / (fovy_deg.to_radians() / 2.0).tan()
}

/// The pinhole matrix K (row-major) of a MuJoCo camera rendered at `height`×`width`, for
/// the camera frame with x right, y down, z forward (MuJoCo's camera frame with y and z
/// negated): fx = fy = [`focal_px`], cx = (W−1)/2, cy = (H−1)/2.
pub fn intrinsics(fovy_deg: f64, height: usize, width: usize) -> [[f64; 3]; 3] {
    let f = focal_px(fovy_deg, height);
    [
        [f, 0.0, (width as f64 - 1.0) / 2.0],
        [0.0, f, (height as f64 - 1.0) / 2.0],
        [0.0, 0.0, 1.0],
    ]
}

/// `point` (world, m) in the camera's own frame: xmatᵀ (point − pos). MuJoCo's camera frame
/// has x right, y up, and looks along −z.
pub fn to_camera(pose: &CameraPose, point: [f64; 3]) -> [f64; 3] {
    let d = [
        point[0] - pose.pos[0],
        point[1] - pose.pos[1],
        point[2] - pose.pos[2],
    ];
    let m = &pose.xmat;
    // Column j of the row-major xmat is camera axis j in world coordinates.
    std::array::from_fn(|j| m[j] * d[0] + m[3 + j] * d[1] + m[6 + j] * d[2])
}

/// `pose`'s camera rendered at `height`×`width` as the runtime's OpenCV pinhole
/// (`models::geometry::PinholeCamera`: x right, y down, looking along +z, i.e. MuJoCo's camera
/// axes times diag(1, −1, −1)), with [`intrinsics`]: one projection for the world's boxes,
/// the relabelling and the tests.
pub fn pinhole(pose: &CameraPose, height: usize, width: usize) -> models::geometry::PinholeCamera {
    use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
    let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let r = Matrix3::from_row_slice(&pose.xmat) * flip;
    let k = intrinsics(pose.fovy_deg, height, width);
    models::geometry::PinholeCamera {
        name: pose.name.clone(),
        width: width as u32,
        height: height as u32,
        fx: k[0][0],
        fy: k[1][1],
        cx: k[0][2],
        cy: k[1][2],
        world_from_camera: Isometry3::from_parts(
            Translation3::new(pose.pos[0], pose.pos[1], pose.pos[2]),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
        ),
    }
}

/// The pixel (u, v) at which the camera, rendered at `height`×`width`, sees the camera-frame
/// point `c` ([`to_camera`]); `None` when it is not in front of the camera. The pixel may lie
/// outside the image. Projected by [`pinhole`].
pub fn project_camera_point(
    pose: &CameraPose,
    height: usize,
    width: usize,
    c: [f64; 3],
) -> Option<[f64; 2]> {
    let camera = pinhole(pose, height, width);
    let p = camera
        .project_camera(&nalgebra::Point3::new(c[0], -c[1], -c[2]))
        .ok()?;
    Some([
        f64::from(p.uv.x) * width as f64,
        f64::from(p.uv.y) * height as f64,
    ])
}

/// The pixel (u, v) at which `pose`'s camera, rendered at `height`×`width`, sees the world
/// point `point` (m); `None` when the point is not in front of the camera. The pixel may lie
/// outside the image.
pub fn project(
    pose: &CameraPose,
    height: usize,
    width: usize,
    point: [f64; 3],
) -> Option<[f64; 2]> {
    project_camera_point(pose, height, width, to_camera(pose, point))
}

/// The 2D box `[u_min, v_min, u_max, v_max]` (pixels, clipped to the image's extent
/// −0.5 ..= W − 0.5, −0.5 ..= H − 0.5) of a box-shaped body: centre `pos` (world, m),
/// orientation `quat` (w, x, y, z), half extents `half` (m, along the body's axes).
/// The part of the body nearer than `near` m in front of the camera is cut off first (as the
/// renderer's near plane does), so a body partly behind the camera still gets the box of
/// what lies in front. `None` when nothing of it lies in front of `near` or its box misses
/// the image.
pub fn cuboid_box(
    pose: &CameraPose,
    height: usize,
    width: usize,
    pos: [f64; 3],
    quat: [f64; 4],
    half: [f64; 3],
    near: f64,
) -> Option<[f64; 4]> {
    let r = quat_matrix(quat);
    // Corner k has the sign of axis a from bit a of k.
    let corners: [[f64; 3]; 8] = std::array::from_fn(|k| {
        let local: [f64; 3] =
            std::array::from_fn(|a| if k >> a & 1 == 1 { half[a] } else { -half[a] });
        let world: [f64; 3] = std::array::from_fn(|i| {
            pos[i] + r[i][0] * local[0] + r[i][1] * local[1] + r[i][2] * local[2]
        });
        to_camera(pose, world)
    });
    let depth = |c: &[f64; 3]| -c[2];
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut add = |c: [f64; 3]| {
        if let Some(p) = project_camera_point(pose, height, width, c) {
            for i in 0..2 {
                lo[i] = lo[i].min(p[i]);
                hi[i] = hi[i].max(p[i]);
            }
        }
    };
    // The clipped body is convex: its projection's box is that of its vertices — the corners
    // in front of the near plane and where edges cross it.
    for (k, c) in corners.iter().enumerate() {
        if depth(c) >= near {
            add(*c);
        }
        for a in 0..3 {
            let other = k | 1 << a;
            if other == k {
                continue;
            }
            let (p, q) = (c, &corners[other]);
            let (dp, dq) = (depth(p) - near, depth(q) - near);
            if (dp < 0.0) != (dq < 0.0) {
                let s = dp / (dp - dq);
                add(std::array::from_fn(|i| p[i] + s * (q[i] - p[i])));
            }
        }
    }
    if lo.iter().chain(&hi).any(|v| !v.is_finite()) {
        return None;
    }
    let (u_max, v_max) = (width as f64 - 0.5, height as f64 - 0.5);
    if hi[0] < -0.5 || lo[0] > u_max || hi[1] < -0.5 || lo[1] > v_max {
        return None;
    }
    Some([
        lo[0].max(-0.5),
        lo[1].max(-0.5),
        hi[0].min(u_max),
        hi[1].min(v_max),
    ])
}

/// The rotation matrix (row-major) of a unit quaternion (w, x, y, z); normalised first.
fn quat_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = if n > 0.0 {
        q.map(|v| v / n)
    } else {
        [1.0, 0.0, 0.0, 0.0]
    };
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at (0, 0, 1) looking straight down (−z world), its up (+y) along world +y:
    /// xmat = identity. fovy 90° at 48×64: f = 24 px, principal point (31.5, 23.5).
    fn down_camera() -> CameraPose {
        CameraPose {
            name: "down".into(),
            fovy_deg: 90.0,
            pos: [0.0, 0.0, 1.0],
            xmat: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        }
    }

    #[test]
    fn projection_matches_a_hand_computed_pinhole() {
        let cam = down_camera();
        assert!((focal_px(90.0, 48) - 24.0).abs() < 1e-12);
        // Straight below: the principal point.
        let p = project(&cam, 48, 64, [0.0, 0.0, 0.0]).unwrap();
        assert!(
            (p[0] - 31.5).abs() < 1e-4 && (p[1] - 23.5).abs() < 1e-4,
            "{p:?}"
        );
        // 0.5 m to the world's +x and +y at depth 1: right of centre by 12 px, and above
        // it (v smaller) by 12 px since the camera's up is +y.
        let p = project(&cam, 48, 64, [0.5, 0.5, 0.0]).unwrap();
        assert!(
            (p[0] - 43.5).abs() < 1e-4 && (p[1] - 11.5).abs() < 1e-4,
            "{p:?}"
        );
        // Behind the camera: none.
        assert_eq!(project(&cam, 48, 64, [0.0, 0.0, 2.0]), None);
        // K agrees with the projection in the x-right, y-down, z-forward frame.
        let k = intrinsics(90.0, 48, 64);
        let c = to_camera(&cam, [0.5, 0.5, 0.0]);
        let (x, y, z) = (c[0], -c[1], -c[2]);
        let u = (k[0][0] * x + k[0][2] * z) / z;
        let v = (k[1][1] * y + k[1][2] * z) / z;
        assert!((u - 43.5).abs() < 1e-4 && (v - 11.5).abs() < 1e-4);
    }

    #[test]
    fn a_turned_camera_uses_the_columns_of_xmat() {
        // Camera at the origin looking along world +x: its −z is +x, so z = −x; up (+y) is
        // world +z; x = y × z = (0,0,1) × (−1,0,0) = (0,−1,0). Columns x, y, z.
        let cam = CameraPose {
            name: "side".into(),
            fovy_deg: 90.0,
            pos: [0.0, 0.0, 0.0],
            xmat: [0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        };
        // 2 m ahead, 1 m to the camera's right (world −y), 0.5 m up: u = 31.5 + 24·1/2,
        // v = 23.5 − 24·0.5/2.
        let p = project(&cam, 48, 64, [2.0, -1.0, 0.5]).unwrap();
        assert!(
            (p[0] - 43.5).abs() < 1e-4 && (p[1] - 17.5).abs() < 1e-4,
            "{p:?}"
        );
    }

    #[test]
    fn cuboid_boxes_are_clipped_and_vanish_out_of_view() {
        let cam = down_camera();
        let id = [1.0, 0.0, 0.0, 0.0];
        // A 0.2 m cube whose top is at depth 0.9 and bottom at 1.1: the box spans the top
        // face's projection, ±0.1·24/0.9 px.
        let b = cuboid_box(&cam, 48, 64, [0.0, 0.0, 0.0], id, [0.1; 3], 0.01).unwrap();
        let e = 0.1 * 24.0 / 0.9;
        let want = [31.5 - e, 23.5 - e, 31.5 + e, 23.5 + e];
        for i in 0..4 {
            assert!((b[i] - want[i]).abs() < 1e-4, "{b:?} vs {want:?}");
        }
        // Turned 90° about z: the same box.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let b2 = cuboid_box(&cam, 48, 64, [0.0; 3], [s, 0.0, 0.0, s], [0.1; 3], 0.01).unwrap();
        for i in 0..4 {
            assert!((b2[i] - want[i]).abs() < 1e-4, "{b2:?}");
        }
        // Far to the side: outside the image. Behind: nothing in front.
        assert_eq!(
            cuboid_box(&cam, 48, 64, [5.0, 0.0, 0.0], id, [0.1; 3], 0.01),
            None
        );
        assert_eq!(
            cuboid_box(&cam, 48, 64, [0.0, 0.0, 3.0], id, [0.1; 3], 0.01),
            None
        );
        // Straddling the camera plane: the part in front reaches past the image's edges,
        // clipped to them.
        let b = cuboid_box(&cam, 48, 64, [0.0, 0.0, 1.0], id, [0.1; 3], 0.01).unwrap();
        assert_eq!(b, [-0.5, -0.5, 63.5, 47.5]);
    }
}
