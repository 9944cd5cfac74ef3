//! Scripted demonstrations: end-effector waypoints for the task, turned into a joint
//! trajectory by inverse kinematics on our own forward kinematics
//! (`models::geometry::PoeArm`, which equals the scene's arm), then replayed in the
//! joint-space scene. gym-aloha's mocap scenes do not follow such waypoints (see
//! docs/world.md), so the joint-space route is the one that works.
//!
//! *lift*: the right arm goes above the cube with the gripper open and pointing down,
//! descends, closes, and lifts; the left arm holds its start pose.
//! *transfer_cube*: the same pick, then the right arm carries the cube to [`MEET`]; the left
//! comes in level from −x with its fingers closing along z on the cube's top and bottom
//! faces (the right fingers hold its ±y faces), closes, and the right lets go and rises.
//! *insertion*: each arm picks its object deep and off-centre (the left the socket, the
//! right the peg), both lift, and the peg lines up with the socket and slides in.

use models::geometry::PoeArm;
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

use std::collections::BTreeMap;

use crate::WorldError;
use crate::task::Task;

/// gym-aloha's START_ARM_POSE for one arm: six joints, then the normalised gripper of its
/// finger position 0.02239 m (computed by the caller's finger mapping).
pub const START_JOINTS: [f64; 6] = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0];
/// gym-aloha's start finger position, m.
pub const START_FINGER_M: f64 = 0.02239;

/// The scene's right arm base in the world: the `aloha-sim` rig's (tests/geometry.rs checks
/// it against MuJoCo's body).
pub fn right_base() -> Isometry3<f64> {
    sim_base("right")
}

/// The scene's left arm base in the world: the `aloha-sim` rig's.
pub fn left_base() -> Isometry3<f64> {
    sim_base("left")
}

/// The base of the `aloha-sim` rig's arm `name` (both are in the compiled-in file, which
/// a test reads).
fn sim_base(name: &str) -> Isometry3<f64> {
    let rig = midmoe_rig::Rig::aloha_sim();
    let base = rig
        .arm(name)
        .expect("the compiled-in aloha-sim rig has a left and a right arm (tested)")
        .base;
    let [x, y, z] = base.position;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), base.yaw.radians()),
    )
}

/// One waypoint: where the end effector is, how open the gripper is (normalised) and when.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Time from the episode's start, s.
    pub t: f64,
    /// End-effector position in the world, m.
    pub pos: [f64; 3],
    /// Normalised gripper, 0 closed … 1 open.
    pub gripper: f64,
}

/// Damped least-squares inverse kinematics on a [`PoeArm`].
#[derive(Debug, Clone)]
pub struct Ik {
    arm: PoeArm,
    limits: [(f64, f64); 6],
}

/// Orientation for a top-down grasp in the base frame: the gripper's x (its approach axis)
/// points down, its y (the fingers' closing axis) along the world axis nearest to the
/// arm's natural one at that waist angle.
pub fn top_down(base: &Isometry3<f64>, target_world: &Point3<f64>) -> UnitQuaternion<f64> {
    let p = base.inverse_transform_point(target_world);
    let yaw = p.y.atan2(p.x);
    let natural = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
    let world_axes = [Vector3::x(), -Vector3::x(), Vector3::y(), -Vector3::y()];
    let y = world_axes
        .iter()
        .map(|a| base.rotation.inverse_transform_vector(a))
        .max_by(|a, b| a.dot(&natural).total_cmp(&b.dot(&natural)))
        .unwrap_or(natural);
    pointing_down_closing_along(y)
}

/// The gripper pointing down (its x along −z), its fingers closing along `y` (base frame,
/// horizontal).
fn pointing_down_closing_along(y: Vector3<f64>) -> UnitQuaternion<f64> {
    let x = Vector3::new(0.0, 0.0, -1.0);
    let z = x.cross(&y);
    let m = Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

impl Ik {
    /// The ViperX-300s within the given joint limits, rad.
    pub fn new(limits: [(f64, f64); 6]) -> Self {
        Self {
            arm: PoeArm::vx300s(),
            limits,
        }
    }

    fn error(&self, q: &[f64; 6], target: &Isometry3<f64>) -> Vector6<f64> {
        let now = self.arm.forward(q);
        let dp = target.translation.vector - now.translation.vector;
        let dr = (target.rotation * now.rotation.inverse()).scaled_axis();
        Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
    }

    /// Joints reaching `target` (base frame) from `seed`; `None` when 200 iterations leave
    /// it more than 1 mm / 0.01 rad away.
    pub fn solve(&self, target: &Isometry3<f64>, seed: &[f64; 6]) -> Option<[f64; 6]> {
        let mut q = *seed;
        let lambda2 = 1e-4;
        for _ in 0..200 {
            let e = self.error(&q, target);
            if e.fixed_rows::<3>(0).norm() < 1e-4 && e.fixed_rows::<3>(3).norm() < 1e-3 {
                return Some(q);
            }
            let mut j = Matrix6::<f64>::zeros();
            let h = 1e-6;
            for i in 0..6 {
                let mut qi = q;
                qi[i] += h;
                // error(q) − error(q + h e_i) ≈ J_i h
                let col = (e - self.error(&qi, target)) / h;
                j.set_column(i, &col);
            }
            let jjt = j * j.transpose() + Matrix6::identity() * lambda2;
            let step = j.transpose() * jjt.try_inverse()? * e;
            for i in 0..6 {
                let s = step[i].clamp(-0.2, 0.2);
                q[i] = (q[i] + s).clamp(self.limits[i].0, self.limits[i].1);
            }
        }
        let e = self.error(&q, target);
        (e.fixed_rows::<3>(0).norm() < 1e-3 && e.fixed_rows::<3>(3).norm() < 1e-2).then_some(q)
    }
}

/// Where the gripper's end-effector point (its fingertips) goes on a cube it grasps from
/// above: 4 mm below the cube's centre (from resting on the table, 2 cm up).
const GRASP_ABOVE_CENTRE_M: f64 = -0.004;
/// Where the cube's centre is handed over in TransferCube: between the arms, 0.2 m up.
pub const MEET: [f64; 3] = [0.0, 0.5, 0.2];
/// How far below the right gripper's end-effector point a lifted cube hangs (it slides to
/// the fingertips as it leaves the table; seen 0.036–0.038 m on every seed tried).
const HANG_M: f64 = 0.037;

/// One arm's part of a script.
#[derive(Debug, Clone)]
pub struct ArmPlan {
    /// The arm's base in the world.
    pub base: Isometry3<f64>,
    /// The end effector's orientation throughout, in the base frame.
    pub orientation: UnitQuaternion<f64>,
    /// When the arm leaves its start pose (joint-space move to the first waypoint), s.
    pub reach_from: f64,
    /// Its waypoints, the first reached at its time by the joint-space move.
    pub waypoints: Vec<Waypoint>,
}

fn wp(t: f64, pos: [f64; 3], gripper: f64) -> Waypoint {
    Waypoint { t, pos, gripper }
}

/// The right arm's pick: above the cube, down, close, up to `lift_z`; times from `t0`.
fn pick_waypoints(cube: [f64; 3], t0: f64, lift_z: f64) -> Vec<Waypoint> {
    let [x, y, _] = cube;
    let grasp_z = cube[2].min(0.02) + GRASP_ABOVE_CENTRE_M;
    vec![
        wp(t0, [x, y, 0.25], 1.0),
        wp(t0 + 1.0, [x, y, 0.12], 1.0),
        wp(t0 + 1.6, [x, y, grasp_z], 1.0),
        wp(t0 + 1.8, [x, y, grasp_z], 1.0),
        wp(t0 + 2.3, [x, y, grasp_z], 0.0),
        wp(t0 + 3.1, [x, y, lift_z], 0.0),
    ]
}

fn centre(objects: &BTreeMap<String, [f64; 7]>, body: &str) -> Result<[f64; 3], String> {
    objects
        .get(body)
        .map(|p| [p[0], p[1], p[2]])
        .ok_or_else(|| format!("the scene has no {body:?}"))
}

/// `task`'s scripted policy for the objects at their start poses (open loop), each arm's
/// part or `None` where the arm holds its start pose.
pub fn task_plan(
    task: Task,
    objects: &BTreeMap<String, [f64; 7]>,
) -> Result<[Option<ArmPlan>; 2], WorldError> {
    let err = |what: String| WorldError::Scripted { task, what };
    let picker = |base: Isometry3<f64>, at: [f64; 3], waypoints| ArmPlan {
        orientation: top_down(&base, &Point3::from(at)),
        base,
        reach_from: 0.0,
        waypoints,
    };
    match task {
        Task::Lift => {
            let cube = centre(objects, "box").map_err(err)?;
            let mut w = pick_waypoints(cube, 1.2, 0.18);
            let last = w[w.len() - 1];
            w.push(wp(last.t + 0.9, last.pos, 0.0));
            Ok([None, Some(picker(right_base(), cube, w))])
        }
        Task::TransferCube => {
            // The right arm carries the cube to MEET (it hangs HANG_M below the gripper);
            // the left comes in level from −x, fingers closing along z on the cube's top and
            // bottom faces (the right fingers hold its ±y faces), then the right lets go and
            // rises.
            let cube = centre(objects, "box").map_err(err)?;
            let above = [MEET[0], MEET[1], MEET[2] + HANG_M];
            let mut r = pick_waypoints(cube, 1.0, 0.18);
            r.extend([
                wp(5.0, above, 0.0),
                wp(6.1, above, 0.0),
                wp(6.5, above, 1.0),
                wp(7.1, [above[0], above[1], above[2] + 0.08], 1.0),
                wp(7.4, [above[0], above[1], above[2] + 0.08], 1.0),
            ]);
            let tip = [MEET[0] + 0.005, MEET[1], MEET[2]];
            let left = ArmPlan {
                base: left_base(),
                orientation: level_closing_along_z(),
                reach_from: 3.0,
                waypoints: vec![
                    wp(5.0, [tip[0] - 0.12, tip[1], tip[2]], 1.0),
                    wp(5.6, tip, 1.0),
                    wp(6.0, tip, 0.0),
                    wp(7.4, tip, 0.0),
                ],
            };
            Ok([Some(left), Some(picker(right_base(), cube, r))])
        }
        Task::Insertion => {
            // Each arm picks its object deep (fingertips 3 mm over the table, the 6 cm pads
            // along x) off-centre, so the ends that meet stay free: the left the socket by
            // its −x part, the right the peg by its +x half; both lift, the socket goes to
            // SOCKET_AT, the peg lines up with it 4 cm out and slides in until its end is
            // 3 cm inside (the pin starts at 2 cm). A deep grasp does not slip, so where
            // each object sits in its gripper is known from the pick.
            let peg = centre(objects, "peg").map_err(err)?;
            let socket = centre(objects, "socket").map_err(err)?;
            let (grab_socket, grab_peg) = (-0.02, 0.03);
            let at_socket = [socket[0] + grab_socket, socket[1], DEEP_EE_Z];
            let at_peg = [peg[0] + grab_peg, peg[1], DEEP_EE_Z];
            // The objects' centres from their gripper's end-effector point.
            let d_socket = [-grab_socket, 0.0, socket[2] - DEEP_EE_Z];
            let d_peg = [-grab_peg, 0.0, peg[2] - DEEP_EE_Z];
            let minus = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
            let left_meet = minus(SOCKET_AT, d_socket);
            let mouth = SOCKET_AT[0] + HALF_LENGTH_M;
            let line = |x: f64| minus([x, SOCKET_AT[1], SOCKET_AT[2]], d_peg);
            let (outside, inside) = (
                line(mouth + HALF_LENGTH_M + 0.04),
                line(mouth + HALF_LENGTH_M - 0.03),
            );
            let mut l = deep_pick(at_socket, 1.0);
            l.extend([wp(4.9, left_meet, 0.0), wp(7.8, left_meet, 0.0)]);
            let mut r = deep_pick(at_peg, 1.0);
            r.extend([
                wp(4.9, outside, 0.0),
                wp(5.2, outside, 0.0),
                wp(6.2, inside, 0.0),
                wp(7.8, inside, 0.0),
            ]);
            let across = |base: Isometry3<f64>, at: [f64; 3], waypoints| ArmPlan {
                orientation: top_down_across_y(&base, &Point3::from(at)),
                base,
                reach_from: 0.0,
                waypoints,
            };
            Ok([
                Some(across(left_base(), at_socket, l)),
                Some(across(right_base(), at_peg, r)),
            ])
        }
    }
}

/// Where the socket's centre is held for the insertion.
pub const SOCKET_AT: [f64; 3] = [-0.08, 0.5, 0.22];
/// Half the length of gym-aloha's peg and socket (both 0.12 m along x).
const HALF_LENGTH_M: f64 = 0.06;
/// The end-effector height of a deep pick: the fingertips reach 4.65 cm past the
/// end-effector point (the finger meshes), so this leaves them 3 mm over the table.
const DEEP_EE_Z: f64 = 0.0495;

/// A deep pick at `at` (its z is [`DEEP_EE_Z`]) from `t0`: above, down, a dwell, close, a
/// dwell while the fingers (slow: kp 200) close, then up to 0.25 m.
fn deep_pick(at: [f64; 3], t0: f64) -> Vec<Waypoint> {
    let [x, y, z] = at;
    vec![
        wp(t0, [x, y, 0.15], 1.0),
        wp(t0 + 0.8, [x, y, z], 1.0),
        wp(t0 + 1.0, [x, y, z], 1.0),
        wp(t0 + 1.5, [x, y, z], 0.0),
        wp(t0 + 2.1, [x, y, z], 0.0),
        wp(t0 + 2.9, [x, y, 0.25], 0.0),
    ]
}

/// Pointing down, the fingers closing along the world's y (the sign nearer the arm's natural
/// one): across gym-aloha's peg and socket, which lie along x.
fn top_down_across_y(base: &Isometry3<f64>, target_world: &Point3<f64>) -> UnitQuaternion<f64> {
    let p = base.inverse_transform_point(target_world);
    let yaw = p.y.atan2(p.x);
    let natural = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
    let y = base.rotation.inverse_transform_vector(&Vector3::y());
    pointing_down_closing_along(if y.dot(&natural) >= 0.0 { y } else { -y })
}

/// The left gripper level, pointing along +x (towards the right arm), its fingers closing
/// along the world's z.
pub fn level_closing_along_z() -> UnitQuaternion<f64> {
    let x = Vector3::x();
    let y = Vector3::z();
    let z = x.cross(&y);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(
        &[x, y, z],
    )))
}

/// A scripted episode: per 50 Hz control step, each arm's 6 joint targets and normalised
/// gripper (gym-aloha's order: left, then right).
#[derive(Debug, Clone, PartialEq)]
pub struct Script {
    /// Per step: the left arm's six joints, then its normalised gripper.
    pub left: Vec<[f64; 7]>,
    /// Per step: the right arm's.
    pub right: Vec<[f64; 7]>,
}

/// One stage's joint targets for `plans` (from [`task_plan`]) from the arms' `start` (7
/// each: joints, normalised gripper), at `dt` s per step.
pub fn plan(
    task: Task,
    plans: &[Option<ArmPlan>; 2],
    start: [[f64; 7]; 2],
    limits: [(f64, f64); 6],
    dt: f64,
) -> Result<Script, WorldError> {
    let end = plans
        .iter()
        .flatten()
        .filter_map(|p| p.waypoints.last().map(|w| w.t))
        .fold(0.0, f64::max);
    let steps = (end / dt).round() as usize;
    let ik = Ik::new(limits);
    let mut arms = [Vec::new(), Vec::new()];
    for (side, plan) in plans.iter().enumerate() {
        arms[side] = match plan {
            None => vec![start[side]; steps],
            Some(p) => arm_trajectory(&ik, p, start[side], dt, steps)
                .map_err(|what| WorldError::Scripted { task, what })?,
        };
    }
    let [left, right] = arms;
    Ok(Script { left, right })
}

/// One arm's joint targets for `steps` steps: its start until `reach_from`, a joint-space
/// move to the first waypoint, then inverse kinematics along the waypoints.
fn arm_trajectory(
    ik: &Ik,
    plan: &ArmPlan,
    start: [f64; 7],
    dt: f64,
    steps: usize,
) -> Result<Vec<[f64; 7]>, String> {
    let pose = |pos: [f64; 3]| {
        let p = plan.base.inverse_transform_point(&Point3::from(pos));
        Isometry3::from_parts(Translation3::new(p.x, p.y, p.z), plan.orientation)
    };
    let first = *plan.waypoints.first().ok_or("no waypoints")?;
    let q0: [f64; 6] = std::array::from_fn(|i| start[i]);
    // From the start pose, else from the start turned towards the target (a target near
    // the base, off to the side, can leave damped least squares in a wrist limit).
    let target = pose(first.pos);
    let mut aimed = q0;
    aimed[0] = target.translation.y.atan2(target.translation.x);
    let q_first = [q0, aimed]
        .iter()
        .find_map(|seed| ik.solve(&target, seed))
        .ok_or_else(|| format!("no joint solution at {:?}", first.pos))?;
    let mut q = q_first;
    let mut out = Vec::with_capacity(steps);
    for k in 1..=steps {
        let t = k as f64 * dt;
        if t <= first.t {
            let s = smooth((t - plan.reach_from) / (first.t - plan.reach_from).max(dt));
            let mut step = [0.0; 7];
            for i in 0..6 {
                step[i] = start[i] + s * (q_first[i] - start[i]);
            }
            step[6] = start[6] + s * (first.gripper - start[6]);
            out.push(step);
            continue;
        }
        let (pos, gripper) = interpolate(&plan.waypoints, t);
        q = ik
            .solve(&pose(pos), &q)
            .ok_or_else(|| format!("no joint solution at t = {t:.2} s for {pos:?}"))?;
        out.push([q[0], q[1], q[2], q[3], q[4], q[5], gripper]);
    }
    Ok(out)
}

/// Smoothstep, so joint-space moves start and end at rest.
fn smooth(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

fn interpolate(waypoints: &[Waypoint], t: f64) -> ([f64; 3], f64) {
    let last = waypoints[waypoints.len() - 1];
    for pair in waypoints.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if t <= b.t {
            let s = smooth(((t - a.t) / (b.t - a.t).max(1e-9)).clamp(0.0, 1.0));
            let pos = std::array::from_fn(|i| a.pos[i] + s * (b.pos[i] - a.pos[i]));
            return (pos, a.gripper + s * (b.gripper - a.gripper));
        }
    }
    (last.pos, last.gripper)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_reaches_what_forward_kinematics_says() {
        let ik = Ik::new([
            (-3.1, 3.1),
            (-1.85, 1.25),
            (-1.76, 1.6),
            (-3.1, 3.1),
            (-1.86, 2.23),
            (-3.1, 3.1),
        ]);
        let arm = PoeArm::vx300s();
        let truth = [0.2, -0.3, 0.5, 0.1, 0.6, -0.2];
        let target = arm.forward(&truth);
        let q = ik.solve(&target, &START_JOINTS).expect("reachable");
        let got = arm.forward(&q);
        assert!((got.translation.vector - target.translation.vector).norm() < 1e-3);
        assert!(got.rotation.angle_to(&target.rotation) < 1e-2);
    }
}

/// The joint limits of `arm`'s six gym-aloha joints, rad.
pub fn joint_limits(
    arm: &firmware_bridge::arm::ArmDescription,
) -> Result<[(f64, f64); 6], WorldError> {
    Ok(crate::plant::scene_joints(arm)?.map(|i| {
        let j = &arm.joints()[i];
        (j.min_radians, j.max_radians)
    }))
}

/// How a rollout ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// The highest reward seen.
    pub max_reward: u32,
    /// Whether it reached the task's success reward.
    pub success: bool,
    /// Control steps taken.
    pub steps: usize,
}

/// Resets the world to `seed` and plays `task`'s scripted policy in it, physics only; `each`
/// sees every step's actuator targets and the state they produced. Stops at the script's
/// end (a scripted demonstration holds its last pose until then).
pub fn rollout(
    physics: &mut crate::physics::Physics,
    plants: &[crate::plant::ArmPlant; 2],
    task: Task,
    seed: u64,
    limits: [(f64, f64); 6],
    mut each: impl FnMut(&[f64; crate::physics::ACTUATORS], &crate::physics::PhysicsState),
) -> Result<Rollout, WorldError> {
    use crate::physics::{ACTUATORS, CONTROL_PERIOD_NS, STEPS_PER_CONTROL};
    let (state, _) = physics.reset(task, seed)?;
    let start = [
        plants[0].measured(&state.qpos),
        plants[1].measured(&state.qpos),
    ];
    let dt = CONTROL_PERIOD_NS as f64 * 1e-9;
    let plans = task_plan(task, &state.objects)?;
    let script = plan(task, &plans, start, limits, dt)?;
    let mut ctrl = [0.0; ACTUATORS];
    let on = [true; ACTUATORS];
    let mut max_reward = 0;
    for (left, right) in script.left.iter().zip(&script.right) {
        plants[0].ctrl_from_joint_vector(left, &mut ctrl);
        plants[1].ctrl_from_joint_vector(right, &mut ctrl);
        let s = physics.step(&ctrl, &on, STEPS_PER_CONTROL)?;
        max_reward = max_reward.max(s.reward);
        each(&ctrl, &s);
    }
    Ok(Rollout {
        max_reward,
        success: max_reward >= task.success_reward(),
        steps: script.right.len(),
    })
}
