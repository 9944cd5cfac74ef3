//! Space-frame product of exponentials (Lynch & Park, *Modern Robotics* §4.1):
//! `T(θ) = e^[S1]θ1 ⋯ e^[S6]θ6 · M`, and the two arms of the ALOHA rig.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::GeometryError;

/// ALOHA's qpos: 6 joints + 1 gripper per arm, left arm first.
pub const QPOS_LEN: usize = 14;

/// A screw axis `S = (ω, v)` in the space frame: `ω` the unit rotation axis (zero for a
/// prismatic joint), `v = −ω × q` for a point `q` on the axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScrewAxis {
    /// Unit rotation axis in the space frame (zero for a prismatic joint).
    pub omega: Vector3<f64>,
    /// Linear part `−ω × q` (metres for a revolute joint's unit `ω`).
    pub v: Vector3<f64>,
}

impl ScrewAxis {
    /// An axis from `ω` and `v` as arrays.
    pub const fn new(omega: [f64; 3], v: [f64; 3]) -> Self {
        Self {
            omega: Vector3::new(omega[0], omega[1], omega[2]),
            v: Vector3::new(v[0], v[1], v[2]),
        }
    }
}

/// `[ω]`, the skew-symmetric matrix with `[ω] p = ω × p`.
fn skew(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// The matrix exponential `e^[S]θ` as a 4×4 homogeneous transform (MR eq. 3.88):
/// rotation by Rodrigues, `R = I + sin θ [ω] + (1 − cos θ) [ω]²`, translation
/// `G(θ) v` with `G(θ) = I θ + (1 − cos θ) [ω] + (θ − sin θ) [ω]²`. A zero `ω` is a
/// prismatic joint: `R = I`, translation `v θ`.
pub fn exp_twist(screw: &ScrewAxis, theta: f64) -> Matrix4<f64> {
    let (rotation, translation) = if screw.omega.norm_squared() == 0.0 {
        (Matrix3::identity(), screw.v * theta)
    } else {
        let w = skew(&screw.omega);
        let w2 = w * w;
        let (s, c) = theta.sin_cos();
        let r = Matrix3::identity() + w * s + w2 * (1.0 - c);
        let g = Matrix3::identity() * theta + w * (1.0 - c) + w2 * (theta - s);
        (r, g * screw.v)
    };
    let mut t = Matrix4::identity();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation);
    t.fixed_view_mut::<3, 1>(0, 3).copy_from(&translation);
    t
}

/// A 6-joint arm in product-of-exponentials form.
#[derive(Debug, Clone, PartialEq)]
pub struct PoeArm {
    /// `M`: the end effector's pose in the base frame at zero joints.
    pub home: Isometry3<f64>,
    /// Space-frame screw axes, base to wrist.
    pub screws: [ScrewAxis; 6],
}

impl PoeArm {
    /// The ViperX-300s exactly as policy.md gives it (interbotix `mr_descriptions.py`,
    /// class `vx300s`): `M` translates by (0.536494, 0, 0.42705) m with no rotation.
    pub fn vx300s() -> Self {
        Self {
            home: Isometry3::translation(0.536494, 0.0, 0.42705),
            screws: [
                ScrewAxis::new([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
                ScrewAxis::new([0.0, 1.0, 0.0], [-0.12705, 0.0, 0.0]),
                ScrewAxis::new([0.0, 1.0, 0.0], [-0.42705, 0.0, 0.05955]),
                ScrewAxis::new([1.0, 0.0, 0.0], [0.0, 0.42705, 0.0]),
                ScrewAxis::new([0.0, 1.0, 0.0], [-0.42705, 0.0, 0.35955]),
                ScrewAxis::new([1.0, 0.0, 0.0], [0.0, 0.42705, 0.0]),
            ],
        }
    }

    /// `T(θ)` as a homogeneous matrix, multiplied in the same order as `FKinSpace`.
    pub fn forward_matrix(&self, joints: &[f64; 6]) -> Matrix4<f64> {
        let mut t = Matrix4::<f64>::identity();
        for (screw, &theta) in self.screws.iter().zip(joints) {
            t *= exp_twist(screw, theta);
        }
        t * self.home.to_homogeneous()
    }

    /// The end effector's pose in the base frame.
    pub fn forward(&self, joints: &[f64; 6]) -> Isometry3<f64> {
        isometry_from_matrix(&self.forward_matrix(joints))
    }
}

/// Converts a rigid homogeneous transform (a product of exact rotations, so orthonormal to
/// rounding) to an isometry.
fn isometry_from_matrix(t: &Matrix4<f64>) -> Isometry3<f64> {
    let r: Matrix3<f64> = t.fixed_view::<3, 3>(0, 0).into_owned();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Isometry3::from_parts(Translation3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]), rotation)
}

/// One arm of the bimanual rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmSide {
    /// The arm whose joints come first in the qpos.
    Left,
    /// The arm whose joints start at qpos index 7.
    Right,
}

impl ArmSide {
    /// Both arms, left first (qpos order).
    pub const BOTH: [Self; 2] = [Self::Left, Self::Right];

    /// Index of this arm's first joint in the 14-value qpos.
    pub const fn qpos_offset(self) -> usize {
        match self {
            Self::Left => 0,
            Self::Right => 7,
        }
    }
}

/// Two identical arms placed in the world by their base poses.
///
/// qpos layout (ALOHA, 14): `[left waist..wrist_rotate (6), left gripper, right 6, right gripper]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Bimanual {
    /// The kinematics both arms share, in each base's frame.
    pub arm: PoeArm,
    /// `world_from_base` of the left arm.
    pub left_base: Isometry3<f64>,
    /// `world_from_base` of the right arm.
    pub right_base: Isometry3<f64>,
}

impl Bimanual {
    /// The ALOHA bench of [`super::RigConfig::aloha`]: two vx300s facing each other across
    /// the table (bases at x = ∓0.35 m, the right arm turned by π about z).
    pub fn aloha() -> Self {
        super::RigConfig::aloha().bimanual()
    }

    /// The six joint angles of `side` from a 14-value qpos.
    pub fn joints(qpos: &[f32], side: ArmSide) -> Result<[f64; 6], GeometryError> {
        if qpos.len() != QPOS_LEN {
            return Err(GeometryError::QposLength {
                got: qpos.len(),
                want: QPOS_LEN,
            });
        }
        let o = side.qpos_offset();
        let joints: [f64; 6] = std::array::from_fn(|i| f64::from(qpos[o + i]));
        if joints.iter().any(|j| !j.is_finite()) {
            return Err(GeometryError::NonFinite { what: "qpos" });
        }
        Ok(joints)
    }

    /// `world_from_base` of `side`.
    pub fn base(&self, side: ArmSide) -> &Isometry3<f64> {
        match side {
            ArmSide::Left => &self.left_base,
            ArmSide::Right => &self.right_base,
        }
    }

    /// The end effector of `side` in the world frame.
    pub fn end_effector(
        &self,
        qpos: &[f32],
        side: ArmSide,
    ) -> Result<Isometry3<f64>, GeometryError> {
        let joints = Self::joints(qpos, side)?;
        Ok(self.base(side) * self.arm.forward(&joints))
    }
}
