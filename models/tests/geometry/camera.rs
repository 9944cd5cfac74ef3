//! Pinhole projection.

use super::*;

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
