//! Per-arm calibration: where each joint's zero is, which way it turns, and
//! the range it may use. Stored per arm id (a serial number or a label on the
//! arm), so the same arm keeps its calibration across setups.
//!
//! Driver units ("raw") become the project's joint units by
//! `q = direction · (raw − zero_offset)`; limits are in project units.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::safety::JointLimits;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub arm_id: String,
    /// Raw reading at the joint's zero.
    pub zero_offset: Vec<f32>,
    /// +1 or −1 per joint.
    pub direction: Vec<f32>,
    pub lower: Vec<f32>,
    pub upper: Vec<f32>,
}

impl Calibration {
    /// No offsets, no flips, the given limits: an arm used as it comes.
    pub fn identity(arm_id: &str, limits: &JointLimits) -> Self {
        let n = limits.len();
        Self {
            arm_id: arm_id.to_string(),
            zero_offset: vec![0.0; n],
            direction: vec![1.0; n],
            lower: limits.lower.clone(),
            upper: limits.upper.clone(),
        }
    }

    pub fn limits(&self) -> JointLimits {
        JointLimits::new(self.lower.clone(), self.upper.clone()).expect("validated on load")
    }

    pub fn to_joint(&self, raw: &[f32]) -> Vec<f32> {
        raw.iter().enumerate().map(|(j, r)| self.direction[j] * (r - self.zero_offset[j])).collect()
    }

    pub fn to_raw(&self, q: &[f32]) -> Vec<f32> {
        q.iter().enumerate().map(|(j, v)| v * self.direction[j] + self.zero_offset[j]).collect()
    }

    /// Velocities and efforts: no offset, only the direction.
    pub fn to_joint_rate(&self, raw: &[f32]) -> Vec<f32> {
        raw.iter().enumerate().map(|(j, r)| self.direction[j] * r).collect()
    }

    fn validate(&self, joints: usize) -> Result<(), Invalid> {
        for (field, v) in [
            ("zero_offset", &self.zero_offset),
            ("direction", &self.direction),
            ("lower", &self.lower),
            ("upper", &self.upper),
        ] {
            if v.len() != joints {
                return Err(Invalid::Entries { field, entries: v.len(), joints });
            }
            if let Some(joint) = v.iter().position(|x| !x.is_finite()) {
                return Err(Invalid::NotFinite { field, joint });
            }
        }
        if let Some(joint) = self.direction.iter().position(|d| *d != 1.0 && *d != -1.0) {
            return Err(Invalid::Direction { joint, value: self.direction[joint] });
        }
        JointLimits::new(self.lower.clone(), self.upper.clone()).map(|_| ()).map_err(Invalid::Limits)
    }

    /// The file of `arm_id` in `dir`.
    pub fn path(dir: &Path, arm_id: &str) -> PathBuf {
        let safe: String =
            arm_id.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
        dir.join(format!("{safe}.toml"))
    }

    /// Loads `arm_id`'s calibration from `dir`; `None` when it has none yet.
    pub fn load(dir: &Path, arm_id: &str, joints: usize) -> Result<Option<Self>, CalibrationError> {
        let path = Self::path(dir, arm_id);
        let file = |why: Invalid| CalibrationError::Invalid { path: path.clone(), why };
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(CalibrationError::Io { path, source: e }),
        };
        let cal: Self = toml::from_str(&text).map_err(|e| file(Invalid::Toml(e.message().to_string())))?;
        if cal.arm_id != arm_id {
            return Err(file(Invalid::OtherArm { found: cal.arm_id, wanted: arm_id.to_string() }));
        }
        cal.validate(joints).map_err(file)?;
        Ok(Some(cal))
    }

    /// Writes atomically (temp file + rename): a crash never leaves half a file.
    pub fn save(&self, dir: &Path) -> Result<PathBuf, CalibrationError> {
        let path = Self::path(dir, &self.arm_id);
        self.validate(self.zero_offset.len()).map_err(|why| CalibrationError::Invalid { path: path.clone(), why })?;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CalibrationError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let tmp = path.with_extension("toml.tmp");
        let text = toml::to_string(self).expect("a calibration is plain numbers and a name");
        std::fs::write(&tmp, text).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io(&path))?;
        Ok(path)
    }
}

/// A calibration file that cannot be read, written or used, by path.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {why}", path.display())]
    Invalid { path: PathBuf, why: Invalid },
}

/// What is wrong inside a calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Invalid {
    #[error("{0}")]
    Toml(String),
    #[error("is for arm `{found}`, not `{wanted}`")]
    OtherArm { found: String, wanted: String },
    #[error("`{field}` has {entries} entries; the arm has {joints} joints")]
    Entries { field: &'static str, entries: usize, joints: usize },
    #[error("`{field}` joint {joint} is not a finite number")]
    NotFinite { field: &'static str, joint: usize },
    #[error("`direction` joint {joint} is {value}; it must be 1 or -1")]
    Direction { joint: usize, value: f32 },
    #[error(transparent)]
    Limits(#[from] crate::safety::LimitsError),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cal() -> Calibration {
        Calibration {
            arm_id: "piper-0042".into(),
            zero_offset: vec![0.1, -0.2],
            direction: vec![1.0, -1.0],
            lower: vec![-1.0, -2.0],
            upper: vec![1.0, 2.0],
        }
    }

    #[test]
    fn joint_and_raw_are_inverse() {
        let c = cal();
        let raw = [0.6, 0.3];
        let q = c.to_joint(&raw);
        assert!((q[0] - 0.5).abs() < 1e-6 && (q[1] + 0.5).abs() < 1e-6, "{q:?}");
        let back = c.to_raw(&q);
        assert!((back[0] - 0.6).abs() < 1e-6 && (back[1] - 0.3).abs() < 1e-6);
    }

    #[test]
    fn saves_and_loads_per_arm_id() {
        let dir = std::env::temp_dir().join(format!("foresight-cal-{}", std::process::id()));
        let c = cal();
        let path = c.save(&dir).unwrap();
        assert!(path.ends_with("piper-0042.toml"));
        assert_eq!(Calibration::load(&dir, "piper-0042", 2).unwrap(), Some(c));
        assert_eq!(Calibration::load(&dir, "another", 2).unwrap(), None);
        let err = Calibration::load(&dir, "piper-0042", 7).unwrap_err().to_string();
        assert!(err.contains("piper-0042.toml") && err.contains("7 joints"), "{err}");
        std::fs::write(
            &path,
            "arm_id = \"piper-0042\"\nzero_offset = [0, 0]\ndirection = [1, 2]\nlower = [-1, -1]\nupper = [1, 1]\n",
        )
        .unwrap();
        let err = Calibration::load(&dir, "piper-0042", 2).unwrap_err();
        assert!(matches!(&err, CalibrationError::Invalid { why: Invalid::Direction { joint: 1, .. }, .. }), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
