//! Forward kinematics of the arms Foresight draws: a serial chain of
//! revolute joints read from `assets/robots/<name>.toml`. For display (the
//! window's 3-D view, end-effector paths in the `.rrd`), not for control.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("cannot read the robot description {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: joint `{joint}`: {message}")]
    Joint { path: PathBuf, joint: String, message: String },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointFile {
    name: String,
    origin: [f64; 3],
    axis: [f64; 3],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ToolFile {
    origin: [f64; 3],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotFile {
    name: String,
    joint: Vec<JointFile>,
    tool: ToolFile,
}

/// One revolute joint: where it sits in its parent's frame and its axis.
#[derive(Debug, Clone)]
pub struct Joint {
    pub name: String,
    pub origin: Vector3<f64>,
    pub axis: Unit<Vector3<f64>>,
}

#[derive(Debug, Clone)]
pub struct RobotModel {
    pub name: String,
    pub joints: Vec<Joint>,
    /// The tool point (between the fingers) in the last joint's frame.
    pub tool: Vector3<f64>,
}

/// Where the shipped descriptions live.
pub fn robots_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/robots")
}

impl RobotModel {
    /// A shipped description by name (`vx300s`, `piper`).
    pub fn shipped(name: &str) -> Result<RobotModel, RobotError> {
        RobotModel::load(&robots_dir().join(format!("{name}.toml")))
    }

    pub fn load(path: &Path) -> Result<RobotModel, RobotError> {
        let text = std::fs::read_to_string(path).map_err(|source| RobotError::Read { path: path.into(), source })?;
        RobotModel::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<RobotModel, RobotError> {
        let file: RobotFile =
            toml::from_str(text).map_err(|e| RobotError::Parse { path: path.into(), message: e.to_string() })?;
        if file.joint.is_empty() {
            return Err(RobotError::Parse { path: path.into(), message: "no [[joint]]".into() });
        }
        let mut joints = Vec::new();
        for j in file.joint {
            let axis = Vector3::from(j.axis);
            if !(axis.norm() > 1e-9) {
                return Err(RobotError::Joint {
                    path: path.into(),
                    joint: j.name,
                    message: format!("axis {:?} has no direction", j.axis),
                });
            }
            joints.push(Joint { name: j.name, origin: Vector3::from(j.origin), axis: Unit::new_normalize(axis) });
        }
        Ok(RobotModel { name: file.name, joints, tool: Vector3::from(file.tool.origin) })
    }

    /// Points of the drawn chain in the world: the base, every joint, the
    /// tool. `q` gives one angle per joint (extra values, like the gripper,
    /// are ignored; missing ones count as 0).
    pub fn chain(&self, base: &Isometry3<f64>, q: &[f32]) -> Vec<Point3<f64>> {
        let mut frame = *base;
        let mut points = vec![frame * Point3::origin()];
        for (i, j) in self.joints.iter().enumerate() {
            let angle = q.get(i).copied().unwrap_or(0.0) as f64;
            frame *=
                Isometry3::from_parts(Translation3::from(j.origin), UnitQuaternion::from_axis_angle(&j.axis, angle));
            points.push(frame * Point3::origin());
        }
        points.push(frame * Point3::from(self.tool));
        points
    }

    pub fn tool_point(&self, base: &Isometry3<f64>, q: &[f32]) -> Point3<f64> {
        *self.chain(base, q).last().expect("a chain has a tool point")
    }
}

/// A follower's chain and where it stands in the world.
#[derive(Debug, Clone)]
pub struct PlacedArm {
    pub robot: std::sync::Arc<RobotModel>,
    pub base: Isometry3<f64>,
}

impl PlacedArm {
    pub fn chain(&self, q: &[f32]) -> Vec<Point3<f64>> {
        self.robot.chain(&self.base, q)
    }

    /// The tool point at every row of an action chunk, whose rows hold this
    /// arm's joints at `offset..offset + joints` (the followers' joints one
    /// arm after the other); rows too short are skipped.
    pub fn tool_path(&self, rows: &[Vec<f32>], offset: usize, joints: usize) -> Vec<Point3<f64>> {
        rows.iter()
            .filter(|r| r.len() >= offset + joints)
            .map(|r| self.robot.tool_point(&self.base, &r[offset..offset + joints]))
            .collect()
    }
}

/// Every follower of `setup` placed for drawing (`None` for an arm without
/// a description), in `setup.followers()` order.
pub fn placed_followers(setup: &crate::setup::Setup) -> Vec<Option<PlacedArm>> {
    let followers = setup.followers();
    let count = followers.len();
    followers
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let name = f.robot?;
            match RobotModel::shipped(name) {
                Ok(robot) => Some(PlacedArm { robot: std::sync::Arc::new(robot), base: default_base(i, count) }),
                Err(e) => {
                    tracing::warn!("arm `{}` is not drawn in 3-D: {e}", f.name);
                    None
                }
            }
        })
        .collect()
}

/// Where arm `index` of `count` stands when the setup does not say: in a
/// row along x, 0.938 m apart (ALOHA's spacing), every other one turned to
/// face its neighbour.
pub fn default_base(index: usize, count: usize) -> Isometry3<f64> {
    let x = (index as f64 - (count as f64 - 1.0) / 2.0) * 0.938;
    let yaw = if index % 2 == 1 { std::f64::consts::PI } else { 0.0 };
    Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Point3<f64>, b: [f64; 3]) -> bool {
        (a - Point3::from(b)).norm() < 1e-9
    }

    #[test]
    fn the_vx300s_at_zero_reaches_forward() {
        let r = RobotModel::shipped("vx300s").unwrap();
        assert_eq!(r.joints.len(), 6);
        let p = r.tool_point(&Isometry3::identity(), &[0.0; 7]);
        // Up 0.079 + 0.04805 + 0.3, forward 0.05955 + 0.2 + 0.1 + 0.069744 + 0.11.
        assert!(close(p, [0.539294, 0.0, 0.42705]), "{p}");
    }

    #[test]
    fn the_waist_turns_the_arm_about_z() {
        let r = RobotModel::shipped("vx300s").unwrap();
        let q = [std::f32::consts::FRAC_PI_2, 0.0, 0.0, 0.0, 0.0, 0.0];
        let p = r.tool_point(&Isometry3::identity(), &q);
        assert!((p.x).abs() < 1e-6 && (p.y - 0.539294).abs() < 1e-6 && (p.z - 0.42705).abs() < 1e-6, "{p}");
        // A base pose moves every point.
        let base = default_base(1, 2);
        let moved = r.tool_point(&base, &[0.0; 6]);
        assert!((moved.x - (0.469 - 0.539294)).abs() < 1e-6, "{moved}");
    }

    #[test]
    fn the_shoulder_leans_the_arm_forward_and_down() {
        let r = RobotModel::shipped("vx300s").unwrap();
        let zero = r.tool_point(&Isometry3::identity(), &[0.0; 6]);
        let leaned = r.tool_point(&Isometry3::identity(), &[0.0, 0.5, 0.0, 0.0, 0.0, 0.0]);
        assert!(leaned.z < zero.z, "{leaned} vs {zero}");
        let chain = r.chain(&Isometry3::identity(), &[0.0; 6]);
        assert_eq!(chain.len(), 8, "base, six joints, tool");
    }

    #[test]
    fn piper_loads_and_a_bad_description_names_file_and_joint() {
        assert_eq!(RobotModel::shipped("piper").unwrap().joints.len(), 6);
        let path = Path::new("bad.toml");
        let bad = "name = \"x\"\n[[joint]]\nname = \"j1\"\norigin = [0, 0, 0]\naxis = [0, 0, 0]\n[tool]\norigin = [0, 0, 0]\n";
        let e = RobotModel::parse(bad, path).unwrap_err().to_string();
        assert_eq!(e, "bad.toml: joint `j1`: axis [0.0, 0.0, 0.0] has no direction");
        let e = RobotModel::parse("name = \"x\"\n", path).unwrap_err().to_string();
        assert!(e.starts_with("bad.toml: ") && e.contains("joint"), "{e}");
    }
}
