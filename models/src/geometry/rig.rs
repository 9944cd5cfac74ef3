//! The rig: where the arms' bases and the cameras are. The ALOHA layout is the `aloha-bench`
//! rig's (`rig/aloha-bench.toml`, with the source of every number; [`RigConfig::from_rig`]);
//! a TOML file of this module's own format overrides it field by field.
//!
//! Camera poses are given as a position, a point the optical axis passes through
//! (`look_at`) and an `up` hint: the camera's `z` = `look_at − position` normalised, `x` =
//! `z × up` normalised (image right), `y = z × x` (image down, so `up` points towards
//! the image's top). World cameras are posed in the world frame; wrist cameras are posed
//! in their arm's end-effector frame and move with it (a fixed mount on the gripper).

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::{ArmSide, Bimanual, GeometryError, PinholeCamera, PoeArm};

/// An arm base on the table: a position and a rotation about the world's z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BasePose {
    /// World position of the base frame's origin, metres.
    pub position: [f64; 3],
    /// Rotation about world z, degrees (0: the arm reaches along +x).
    pub yaw_deg: f64,
}

impl BasePose {
    /// The base frame in the world: translation `position`, rotation `yaw_deg` about z.
    pub fn world_from_base(&self) -> Isometry3<f64> {
        let [x, y, z] = self.position;
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_deg.to_radians()),
        )
    }
}

/// What a camera is fixed to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraMount {
    /// Fixed in the world (pose in the world frame).
    World,
    /// On the left gripper (pose in the left end-effector frame).
    LeftWrist,
    /// On the right gripper.
    RightWrist,
}

/// One camera: intrinsics in pixels and a look-at pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Camera name (e.g. `cam_high`).
    pub name: String,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal focal length, pixels.
    pub fx: f64,
    /// Vertical focal length, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// The frame the pose below is given in.
    pub mount: CameraMount,
    /// Camera centre, metres, in the mount's frame.
    pub position: [f64; 3],
    /// A point on the optical axis, in the mount's frame.
    pub look_at: [f64; 3],
    /// Towards the image's top, in the mount's frame (need not be orthogonal to the axis).
    pub up: [f64; 3],
}

impl CameraConfig {
    /// `mount_from_camera` from the look-at description.
    pub fn mount_from_camera(&self) -> Result<Isometry3<f64>, GeometryError> {
        let v = |a: [f64; 3]| Vector3::new(a[0], a[1], a[2]);
        let (position, look_at, up) = (v(self.position), v(self.look_at), v(self.up));
        let bad = |why: &str| GeometryError::BadConfig(format!("camera {}: {why}", self.name));
        if !position
            .iter()
            .chain(&look_at)
            .chain(&up)
            .all(|c| c.is_finite())
        {
            return Err(bad("non-finite position, look_at or up"));
        }
        let z = (look_at - position)
            .try_normalize(1e-9)
            .ok_or_else(|| bad("look_at equals position"))?;
        let x = z
            .cross(&up)
            .try_normalize(1e-9)
            .ok_or_else(|| bad("up is parallel to the optical axis"))?;
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Ok(Isometry3::from_parts(
            Translation3::from(position),
            UnitQuaternion::from_rotation_matrix(&r),
        ))
    }

    fn pinhole(&self, world_from_camera: Isometry3<f64>) -> PinholeCamera {
        PinholeCamera {
            name: self.name.clone(),
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            world_from_camera,
        }
    }
}

/// Everything the metrics need about the rig. Fields left out of a TOML file keep the
/// ALOHA defaults ([`RigConfig::aloha`]); `cameras`, when given, replaces the whole list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// Left arm base.
    pub left_base: BasePose,
    /// Right arm base.
    pub right_base: BasePose,
    /// In the rig's camera order for the defaults.
    pub cameras: Vec<CameraConfig>,
}

impl Default for RigConfig {
    fn default() -> Self {
        Self::aloha()
    }
}

impl RigConfig {
    /// The ALOHA bench at 640×480: the compiled-in `aloha-bench` rig's bases and cameras
    /// (`rig/aloha-bench.toml` gives every number's source; in short: bases 0.70 m apart
    /// facing each other along x, `cam_high` 1 m above the table centre looking down,
    /// `cam_low` in front at 0.10 m, wrist cameras above and behind each gripper looking at
    /// the fingertips; all with the gym-aloha intrinsics, fovy 78°).
    pub fn aloha() -> Self {
        static ALOHA: std::sync::LazyLock<RigConfig> = std::sync::LazyLock::new(|| {
            RigConfig::from_rig(midmoe_rig::Rig::aloha_bench())
                .expect("the compiled-in aloha-bench rig has the geometry (tested)")
        });
        ALOHA.clone()
    }

    /// The geometry of `rig`: its arms `left` and `right` and its cameras, each with a
    /// `geometry` table (intrinsics and a look-at pose in the frame of what carries it).
    pub fn from_rig(rig: &midmoe_rig::Rig) -> Result<Self, GeometryError> {
        let bad = |what: String| GeometryError::BadConfig(format!("rig {}: {what}", rig.name()));
        let base = |name: &str| -> Result<BasePose, GeometryError> {
            let arm = rig
                .arm(name)
                .map_err(|e| GeometryError::BadConfig(e.to_string()))?;
            Ok(BasePose {
                position: arm.base.position,
                yaw_deg: match arm.base.yaw {
                    midmoe_rig::Yaw::Degrees(d) => d,
                    midmoe_rig::Yaw::Radians(r) => r.to_degrees(),
                },
            })
        };
        let mut cameras = Vec::with_capacity(rig.cameras().len());
        for camera in rig.cameras() {
            let mount = match &camera.carried_by {
                midmoe_rig::CarriedBy::World => "world",
                midmoe_rig::CarriedBy::Arm(i) => match rig.arms()[*i].name.as_str() {
                    "left" => "left_wrist",
                    "right" => "right_wrist",
                    other => {
                        return Err(bad(format!(
                            "camera {}: carried by arm {other:?}, neither left nor right",
                            camera.name
                        )));
                    }
                },
            };
            let mut table = camera
                .geometry
                .clone()
                .ok_or_else(|| bad(format!("camera {} has no geometry", camera.name)))?;
            table.insert("name".into(), toml::Value::String(camera.name.clone()));
            table.insert("mount".into(), toml::Value::String(mount.into()));
            let config: CameraConfig = table
                .try_into()
                .map_err(|e| bad(format!("camera {}: {e}", camera.name)))?;
            cameras.push(config);
        }
        let config = Self {
            left_base: base("left")?,
            right_base: base("right")?,
            cameras,
        };
        config.validate()?;
        Ok(config)
    }

    /// Parses and validates a rig (every camera's intrinsics and pose, unique names).
    pub fn from_toml_str(s: &str) -> Result<Self, GeometryError> {
        let rig: Self = toml::from_str(s).map_err(|e| GeometryError::BadConfig(e.to_string()))?;
        rig.validate()?;
        Ok(rig)
    }

    /// Checks what deserialisation cannot.
    pub fn validate(&self) -> Result<(), GeometryError> {
        for base in [&self.left_base, &self.right_base] {
            if !base.position.iter().all(|c| c.is_finite()) || !base.yaw_deg.is_finite() {
                return Err(GeometryError::BadConfig(
                    "non-finite arm base pose".to_owned(),
                ));
            }
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            if self.cameras[..i].iter().any(|c| c.name == cam.name) {
                return Err(GeometryError::BadConfig(format!(
                    "camera {} is listed twice",
                    cam.name
                )));
            }
            cam.pinhole(cam.mount_from_camera()?).validate()?;
        }
        Ok(())
    }

    /// The two arms placed by the base poses.
    pub fn bimanual(&self) -> Bimanual {
        Bimanual {
            arm: PoeArm::vx300s(),
            left_base: self.left_base.world_from_base(),
            right_base: self.right_base.world_from_base(),
        }
    }

    /// The name of the camera at `index` (an expert config's `camera`; the defaults follow
    /// the rig's order).
    pub fn camera_name(&self, index: usize) -> Result<&str, GeometryError> {
        self.cameras
            .get(index)
            .map(|c| c.name.as_str())
            .ok_or_else(|| GeometryError::UnknownCamera(format!("#{index}")))
    }

    /// The camera's configuration by name.
    pub fn camera_config(&self, name: &str) -> Result<&CameraConfig, GeometryError> {
        self.cameras
            .iter()
            .find(|c| c.name == name)
            .ok_or_else(|| GeometryError::UnknownCamera(name.to_owned()))
    }

    /// The camera posed at the moment the arms are at `qpos` (world cameras ignore it;
    /// wrist cameras follow their end effector).
    pub fn camera(&self, name: &str, qpos: &[f32]) -> Result<PinholeCamera, GeometryError> {
        self.camera_with(&self.bimanual(), name, qpos)
    }

    /// [`Self::camera`] with the arms already built (saves rebuilding them per frame).
    pub fn camera_with(
        &self,
        arms: &Bimanual,
        name: &str,
        qpos: &[f32],
    ) -> Result<PinholeCamera, GeometryError> {
        let cfg = self.camera_config(name)?;
        let mount_from_camera = cfg.mount_from_camera()?;
        let world_from_mount = match cfg.mount {
            CameraMount::World => Isometry3::identity(),
            CameraMount::LeftWrist => arms.end_effector(qpos, ArmSide::Left)?,
            CameraMount::RightWrist => arms.end_effector(qpos, ArmSide::Right)?,
        };
        let camera = cfg.pinhole(world_from_mount * mount_from_camera);
        camera.validate()?;
        Ok(camera)
    }
}
