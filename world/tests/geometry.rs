//! Our forward kinematics and camera projection (`models::geometry`) against MuJoCo's own
//! body and camera poses in the world: an independent source for the arm's parameters
//! (the FK golden copies the same M and screw axes as the Rust code).

mod support;

use midmoe_world::physics::{ARM_QPOS, Physics};
use midmoe_world::scripted::{left_base, right_base};
use midmoe_world::task::Task;
use models::geometry::PoeArm;
use nalgebra::{Matrix3, Point3, Vector3};

/// Interbotix's `ee_gripper_link`: 0.1072 m along `gripper_link`'s own x.
const EE_OFFSET_M: f64 = 0.1072;

fn rotation(xmat: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(xmat)
}

#[test]
fn forward_kinematics_matches_mujocos_bodies_on_both_arms() {
    let Some(python) = support::world_python() else {
        return;
    };
    let mut physics = Physics::spawn(&python).expect("physics");
    physics.reset(Task::Lift, 0).unwrap();
    let arm = PoeArm::vx300s();
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let mut uniform = |lo: f64, hi: f64| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        lo + (hi - lo) * (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut worst: f64 = 0.0;
    for _ in 0..20 {
        let mut qpos = [0.0; ARM_QPOS];
        for side in 0..2 {
            for j in 0..6 {
                qpos[side * 8 + j] = uniform(-1.2, 1.2);
            }
            qpos[side * 8 + 6] = 0.03;
            qpos[side * 8 + 7] = -0.03;
        }
        let bodies = physics
            .pose(
                &qpos,
                &["vx300s_left/gripper_link", "vx300s_right/gripper_link"],
            )
            .unwrap();
        for (side, base, name) in [
            (0, left_base(), "vx300s_left/gripper_link"),
            (1, right_base(), "vx300s_right/gripper_link"),
        ] {
            let q: [f64; 6] = std::array::from_fn(|j| qpos[side * 8 + j]);
            let ours = base * arm.forward(&q);
            let body = &bodies[name];
            let r = rotation(&body.xmat);
            let ee = Vector3::from(body.pos) + r.column(0) * EE_OFFSET_M;
            let dp = (ours.translation.vector - ee).norm();
            let dr = (ours.rotation.to_rotation_matrix().matrix() - r).norm();
            worst = worst.max(dp);
            assert!(
                dp < 1e-9 && dr < 1e-9,
                "{name} at {q:?}: {dp} m, {dr} rotation apart"
            );
        }
    }
    eprintln!("forward kinematics vs MuJoCo: worst {worst:.1e} m over 40 poses");
}

#[test]
fn the_cube_appears_where_our_projection_puts_it() {
    let Some(python) = support::world_python() else {
        return;
    };
    let mut physics = Physics::spawn(&python).expect("physics");
    let (h, w) = (120usize, 160usize);
    for seed in [3, 11] {
        let (state, _) = physics.reset(Task::Lift, seed).unwrap();
        let cube = state.objects["box"];
        let mut pixels = Vec::new();
        let rendered = physics
            .render(h, w, &["top", "angle"], &mut pixels)
            .unwrap();
        for (i, cam) in rendered.cameras.iter().enumerate() {
            let frame = &pixels[i * h * w * 3..(i + 1) * h * w * 3];
            let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
            for (k, px) in frame.chunks_exact(3).enumerate() {
                if px[0] > 120 && px[1] < 60 && px[2] < 60 {
                    // Integer coordinates at pixel centres (cameras::intrinsics).
                    sx += (k % w) as f64;
                    sy += (k / w) as f64;
                    n += 1.0;
                }
            }
            assert!(
                n > 4.0,
                "{}: the cube is visible ({n} red pixels)",
                cam.name
            );
            let camera = midmoe_world::cameras::pinhole(cam, h, w);
            let p = camera
                .project_world(&Point3::new(cube[0], cube[1], cube[2]))
                .expect("in front of the camera");
            let (u, v) = (f64::from(p.uv.x) * w as f64, f64::from(p.uv.y) * h as f64);
            let (cu, cv) = (sx / n, sy / n);
            // The red centroid is the visible faces' centre, not the cube's: a couple of
            // pixels at this size.
            assert!(
                (u - cu).abs() < 3.0 && (v - cv).abs() < 3.0,
                "{} seed {seed}: projected ({u:.1}, {v:.1}), rendered centroid ({cu:.1}, {cv:.1})",
                cam.name
            );
        }
    }
}
