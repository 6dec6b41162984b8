//! The scripted operator: end-effector waypoints per task (the ones ACT's
//! scripted policies use), interpolated per control step in the mocap world
//! and rolled out there, so that the result is a joint trajectory a leader
//! can play to the followers.

use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};

use super::world::{EndEffectorWorld, GripperPose, JOINTS};
use super::{AlohaTask, SimError, EPISODE_STEPS};

/// A gripper pose to reach at control step `t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    pub t: usize,
    pub pose: GripperPose,
}

/// MuJoCo's (w, x, y, z) to nalgebra's quaternion and back.
fn to_quaternion(q: [f64; 4]) -> Quaternion<f64> {
    Quaternion::new(q[0], q[1], q[2], q[3])
}

fn to_wxyz(q: Quaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Hamilton product of quaternions (w, x, y, z): `a` then `b` in the body frame.
pub fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    to_wxyz(to_quaternion(a) * to_quaternion(b))
}

/// Rotation by `degrees` about `axis`, as (w, x, y, z).
pub fn quat_axis_angle(axis: [f64; 3], degrees: f64) -> [f64; 4] {
    let axis = Unit::new_normalize(Vector3::from(axis));
    to_wxyz(*UnitQuaternion::from_axis_angle(&axis, degrees.to_radians()).quaternion())
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn wp(t: usize, xyz: [f64; 3], quat: [f64; 4], open: f64) -> Waypoint {
    Waypoint { t, pose: GripperPose { xyz, quat, open } }
}

/// Waypoints for both grippers (left, right), from the start mocap poses
/// and the objects' poses (7 values each: xyz, quat).
pub fn plan(task: AlohaTask, start: [GripperPose; 2], objects: &[f64]) -> (Vec<Waypoint>, Vec<Waypoint>) {
    let [l0, r0] = start;
    let obj = |i: usize| [objects[7 * i], objects[7 * i + 1], objects[7 * i + 2]];
    let y = [0.0, 1.0, 0.0];
    match task {
        AlohaTask::TransferCube => {
            let cube = obj(0);
            let pick = quat_mul(r0.quat, quat_axis_angle(y, -60.0));
            let meet_left = quat_axis_angle([1.0, 0.0, 0.0], 90.0);
            let meet = [0.0, 0.5, 0.25];
            let left = vec![
                wp(0, l0.xyz, l0.quat, 0.0),
                wp(100, add(meet, [-0.1, 0.0, -0.02]), meet_left, 1.0), // approach the meeting point
                wp(260, add(meet, [0.02, 0.0, -0.02]), meet_left, 1.0), // reach it
                wp(310, add(meet, [0.02, 0.0, -0.02]), meet_left, 0.0), // close on the cube
                wp(360, add(meet, [-0.1, 0.0, -0.02]), [1.0, 0.0, 0.0, 0.0], 0.0), // pull it away
                wp(400, add(meet, [-0.1, 0.0, -0.02]), [1.0, 0.0, 0.0, 0.0], 0.0),
            ];
            let right = vec![
                wp(0, r0.xyz, r0.quat, 0.0),
                wp(90, add(cube, [0.0, 0.0, 0.08]), pick, 1.0), // above the cube
                wp(130, add(cube, [0.0, 0.0, -0.015]), pick, 1.0), // down
                wp(170, add(cube, [0.0, 0.0, -0.015]), pick, 0.0), // grasp
                wp(200, add(meet, [0.05, 0.0, 0.0]), pick, 0.0), // towards the meeting point
                wp(220, meet, pick, 0.0),
                wp(310, meet, pick, 1.0),                       // let go once the left has it
                wp(360, add(meet, [0.1, 0.0, 0.0]), pick, 1.0), // back off
                wp(400, add(meet, [0.1, 0.0, 0.0]), pick, 1.0),
            ];
            (left, right)
        }
        AlohaTask::Insertion => {
            let (peg, socket) = (obj(0), obj(1));
            let pick_right = quat_mul(r0.quat, quat_axis_angle(y, -60.0));
            let pick_left = quat_mul(l0.quat, quat_axis_angle(y, 60.0));
            let meet = [0.0, 0.5, 0.15];
            let lift_right = 0.00715;
            let left = vec![
                wp(0, l0.xyz, l0.quat, 0.0),
                wp(120, add(socket, [0.0, 0.0, 0.08]), pick_left, 1.0), // above the socket
                wp(170, add(socket, [0.0, 0.0, -0.03]), pick_left, 1.0), // down
                wp(220, add(socket, [0.0, 0.0, -0.03]), pick_left, 0.0), // grasp
                wp(285, add(meet, [-0.1, 0.0, 0.0]), pick_left, 0.0),   // to the meeting point
                wp(340, add(meet, [-0.05, 0.0, 0.0]), pick_left, 0.0),  // insert
                wp(400, add(meet, [-0.05, 0.0, 0.0]), pick_left, 0.0),
            ];
            let right = vec![
                wp(0, r0.xyz, r0.quat, 0.0),
                wp(120, add(peg, [0.0, 0.0, 0.08]), pick_right, 1.0),
                wp(170, add(peg, [0.0, 0.0, -0.03]), pick_right, 1.0),
                wp(220, add(peg, [0.0, 0.0, -0.03]), pick_right, 0.0),
                wp(285, add(meet, [0.1, 0.0, lift_right]), pick_right, 0.0),
                wp(340, add(meet, [0.05, 0.0, lift_right]), pick_right, 0.0),
                wp(400, add(meet, [0.05, 0.0, lift_right]), pick_right, 0.0),
            ];
            (left, right)
        }
    }
}

/// The pose at step `t`: linear between the surrounding waypoints
/// (MuJoCo normalises the mocap quaternion), held after the last one.
pub fn interpolate(path: &[Waypoint], t: usize) -> GripperPose {
    let next = path.iter().position(|w| w.t > t);
    match next {
        None => path.last().expect("a path has waypoints").pose,
        Some(0) => path[0].pose,
        Some(i) => {
            let (a, b) = (&path[i - 1], &path[i]);
            let f = (t - a.t) as f64 / (b.t - a.t) as f64;
            let lerp = |x: f64, y: f64| x + f * (y - x);
            let mut p = a.pose;
            for k in 0..3 {
                p.xyz[k] = lerp(a.pose.xyz[k], b.pose.xyz[k]);
            }
            for k in 0..4 {
                p.quat[k] = lerp(a.pose.quat[k], b.pose.quat[k]);
            }
            p.open = lerp(a.pose.open, b.pose.open);
            p
        }
    }
}

/// One scripted episode: the joint trajectory to play (one entry per control
/// step, the start pose first) and what it was made from.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstration {
    pub task: AlohaTask,
    pub seed: u32,
    /// Object poses the episode starts from (7 per object).
    pub objects: Vec<f64>,
    pub joints: Vec<[f32; JOINTS]>,
    /// Highest reward the end-effector rollout itself reached.
    pub planning_reward: u8,
}

/// Plans and rolls out one seeded episode in the end-effector world.
pub fn demonstrate(world: &mut EndEffectorWorld, seed: u32) -> Result<Demonstration, SimError> {
    let objects = world.reset(seed)?;
    let start = world.mocap()?;
    let (left, right) = plan(world.task, start, &objects);
    let mut joints = Vec::with_capacity(EPISODE_STEPS + 1);
    joints.push(world.joints()?);
    let mut best = 0;
    for t in 0..EPISODE_STEPS {
        best = best.max(world.step(&interpolate(&left, t), &interpolate(&right, t))?);
        joints.push(world.joints()?);
    }
    Ok(Demonstration { task: world.task, seed, objects, joints, planning_reward: best })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternions_compose_like_rotations() {
        let z90 = quat_axis_angle([0.0, 0.0, 1.0], 90.0);
        let z180 = quat_mul(z90, z90);
        assert!((z180[0]).abs() < 1e-12 && (z180[3] - 1.0).abs() < 1e-12, "{z180:?}");
        let id = quat_mul([1.0, 0.0, 0.0, 0.0], z90);
        assert_eq!(id, z90);
    }

    #[test]
    fn interpolation_is_linear_between_waypoints_and_holds_after() {
        let p = |x: f64, open: f64| GripperPose { xyz: [x, 0.0, 0.0], quat: [1.0, 0.0, 0.0, 0.0], open };
        let path = [Waypoint { t: 0, pose: p(0.0, 0.0) }, Waypoint { t: 10, pose: p(1.0, 1.0) }];
        assert_eq!(interpolate(&path, 0), p(0.0, 0.0));
        let mid = interpolate(&path, 5);
        assert!((mid.xyz[0] - 0.5).abs() < 1e-12 && (mid.open - 0.5).abs() < 1e-12);
        assert_eq!(interpolate(&path, 10), p(1.0, 1.0));
        assert_eq!(interpolate(&path, 99), p(1.0, 1.0));
    }

    #[test]
    fn plans_start_where_the_grippers_are_and_end_at_the_episode_end() {
        let start = [
            GripperPose { xyz: [-0.3, 0.5, 0.3], quat: [1.0, 0.0, 0.0, 0.0], open: 0.0 },
            GripperPose { xyz: [0.3, 0.5, 0.3], quat: [1.0, 0.0, 0.0, 0.0], open: 0.0 },
        ];
        for (task, objects) in [(AlohaTask::TransferCube, vec![0.1; 7]), (AlohaTask::Insertion, vec![0.1; 14])] {
            let (l, r) = plan(task, start, &objects);
            for (path, s) in [(&l, start[0]), (&r, start[1])] {
                assert_eq!(path[0].pose, s);
                assert_eq!(path.last().unwrap().t, EPISODE_STEPS);
                assert!(path.windows(2).all(|w| w[0].t < w[1].t));
            }
        }
    }
}
