//! OpenCV pinhole projection (no distortion): `x_px = fx·X/Z + cx`, `y_px = fy·Y/Z + cy`
//! for a point `(X, Y, Z)` in the camera frame, returned normalised by the image size.

use nalgebra::{Isometry3, Point3};

use super::GeometryError;

/// A calibrated camera posed in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct PinholeCamera {
    /// Camera name as the rig config gives it (e.g. `cam_high`).
    pub name: String,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Horizontal focal length, pixels.
    pub fx: f64,
    /// Vertical focal length, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Camera pose in the world; camera looks along +z, x right, y down (OpenCV convention).
    pub world_from_camera: Isometry3<f64>,
}

/// A projected point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImagePoint {
    /// Normalised image coordinates (`x_px / width`, `y_px / height`).
    pub uv: glam::Vec2,
    /// Metres along the camera's +z axis.
    pub depth: f32,
}

impl PinholeCamera {
    /// Projects a world-frame point.
    pub fn project_world(&self, p: &Point3<f64>) -> Result<ImagePoint, GeometryError> {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(GeometryError::NonFinite {
                what: "world point",
            });
        }
        self.project_camera(&self.world_from_camera.inverse_transform_point(p))
    }

    /// Projects a point already in this camera's frame.
    pub fn project_camera(&self, p: &Point3<f64>) -> Result<ImagePoint, GeometryError> {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(GeometryError::NonFinite {
                what: "camera-frame point",
            });
        }
        if p.z <= 0.0 {
            return Err(GeometryError::BehindCamera {
                camera: self.name.clone(),
                depth: p.z,
            });
        }
        let x = self.fx * p.x / p.z + self.cx;
        let y = self.fy * p.y / p.z + self.cy;
        let u = x / f64::from(self.width);
        let v = y / f64::from(self.height);
        if !(u.is_finite() && v.is_finite()) {
            // A depth so small that X/Z overflows, or a zero-sized image.
            return Err(GeometryError::NonFinite {
                what: "projected point",
            });
        }
        Ok(ImagePoint {
            uv: glam::Vec2::new(u as f32, v as f32),
            depth: p.z as f32,
        })
    }

    /// Checks the intrinsics: a positive size and positive, finite focal lengths.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let finite = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite());
        if self.width == 0 || self.height == 0 || !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(GeometryError::BadConfig(format!(
                "camera {}: {}×{} px, fx {}, fy {}, cx {}, cy {} (size and focal lengths must be \
                 positive, all finite)",
                self.name, self.width, self.height, self.fx, self.fy, self.cx, self.cy
            )));
        }
        Ok(())
    }
}
