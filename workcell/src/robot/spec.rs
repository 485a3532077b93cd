//! The arm as data: the serde form of `assets/robot/*.toml`, and its validation.
//!
//! Everything here is plain arrays so the structs deserialize without nalgebra's serde feature;
//! `super::kinematics::Arm` turns a validated spec into precomputed isometries.

use serde::Deserialize;

/// Number of actuated joints. The kinematics is written for a 6-axis arm.
pub const NUM_JOINTS: usize = 6;

/// The embedded default arm, FANUC M-20iD/25 on a 0.7747 m pedestal.
pub(crate) const M20ID25_TOML: &str = include_str!("../../../assets/robot/fanuc_m20id25.toml");

/// A robot arm description, as read from TOML. Build one with [`RobotSpec::from_toml_str`] or
/// [`RobotSpec::default_m20id25`]; both validate it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    pub name: String,
    pub base: BaseSpec,
    /// Parent to child, J1 first. Exactly [`NUM_JOINTS`].
    pub joints: Vec<JointSpec>,
    pub flange: FlangeSpec,
    pub working_range: WorkingRangeSpec,
    pub home: HomeSpec,
    /// Collision capsules of the moving links.
    #[serde(default)]
    pub capsules: Vec<CapsuleSpec>,
}

/// The fixed base: pedestal and the pose of the robot's base link.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseSpec {
    /// Height of the pedestal top above the floor, m.
    pub pedestal_height_m: f64,
    /// Radius of the pedestal's collision cylinder (centred on J1's axis, floor to top), m.
    pub pedestal_radius_m: f64,
    /// Pose of the base link in the world.
    pub origin_xyz_m: [f64; 3],
    pub origin_rpy_rad: [f64; 3],
    /// Collision capsules fixed to the base link, in the base-link frame.
    #[serde(default)]
    pub capsules: Vec<BaseCapsuleSpec>,
}

/// One revolute joint, URDF-style: child = parent * T(xyz) * R(rpy) * R(axis, q).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointSpec {
    pub name: String,
    pub origin_xyz_m: [f64; 3],
    /// Fixed roll, pitch, yaw (extrinsic x, y, z, as URDF), rad.
    pub origin_rpy_rad: [f64; 3],
    /// Rotation axis in the child frame; normalized on load (must be non-zero).
    pub axis: [f64; 3],
    pub lower_rad: f64,
    pub upper_rad: f64,
    pub max_speed_rad_s: f64,
}

/// The flange frame in J6's link frame (tool z out of the flange).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlangeSpec {
    pub origin_xyz_m: [f64; 3],
    pub origin_rpy_rad: [f64; 3],
}

/// Software joint limits of the Cartesian drive and the tool-down IK, inside the hard limits:
/// they keep the arm on one elbow-up, wrist-unflipped branch, so no command can fold it into a
/// configuration it cannot drive out of.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkingRangeSpec {
    pub lower_rad: [f64; NUM_JOINTS],
    pub upper_rad: [f64; NUM_JOINTS],
}

/// Home: a tool-down flange pose, solved by IK from `seed_rad` when the arm is built.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HomeSpec {
    pub position_m: [f64; 3],
    /// Rotation about the vertical, see `kinematics::tool_down_pose`.
    pub phi_rad: f64,
    pub seed_rad: [f64; NUM_JOINTS],
}

/// A capsule riding on a moving link: segment a-b in the link frame of joint `rides_on`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CapsuleSpec {
    pub name: String,
    /// Name of the joint whose child link carries the capsule ("J1".."J6").
    pub rides_on: String,
    pub a_m: [f64; 3],
    pub b_m: [f64; 3],
    pub radius_m: f64,
}

/// A capsule fixed to the base link, segment a-b in the base-link frame.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseCapsuleSpec {
    pub name: String,
    pub a_m: [f64; 3],
    pub b_m: [f64; 3],
    pub radius_m: f64,
}

/// A spec that failed to parse or validate. Messages name the offending field.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("robot spec is not valid TOML for this schema: {0}")]
    Parse(#[from] toml::de::Error),
    #[error("robot spec: `{field}` {problem}")]
    Invalid { field: String, problem: String },
}

fn invalid(field: impl Into<String>, problem: impl Into<String>) -> SpecError {
    SpecError::Invalid {
        field: field.into(),
        problem: problem.into(),
    }
}

fn check_finite(field: &str, values: &[f64]) -> Result<(), SpecError> {
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return Err(invalid(field, format!("must be finite, got {v}")));
    }
    Ok(())
}

fn check_positive(field: &str, value: f64) -> Result<(), SpecError> {
    if !(value.is_finite() && value > 0.0) {
        return Err(invalid(
            field,
            format!("must be positive and finite, got {value}"),
        ));
    }
    Ok(())
}

impl RobotSpec {
    /// Parse and validate a spec (including that home is reachable).
    pub fn from_toml_str(text: &str) -> Result<RobotSpec, SpecError> {
        let spec: RobotSpec = toml::from_str(text)?;
        spec.validate()?;
        Ok(spec)
    }

    /// The embedded FANUC M-20iD/25 (`assets/robot/fanuc_m20id25.toml`).
    pub fn default_m20id25() -> RobotSpec {
        RobotSpec::from_toml_str(M20ID25_TOML).expect("embedded fanuc_m20id25.toml is valid")
    }

    /// Index (0-based, J1 = 0) of the joint called `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Check the numbers; errors name the field, e.g. `joints[2].upper_rad`. Whether the home
    /// pose is reachable is a question for the kinematics, answered by `Arm::new`.
    pub fn validate(&self) -> Result<(), SpecError> {
        let base = &self.base;
        check_positive("base.pedestal_height_m", base.pedestal_height_m)?;
        check_positive("base.pedestal_radius_m", base.pedestal_radius_m)?;
        check_finite("base.origin_xyz_m", &base.origin_xyz_m)?;
        check_finite("base.origin_rpy_rad", &base.origin_rpy_rad)?;
        if (base.origin_xyz_m[2] - base.pedestal_height_m).abs() > 1e-9 {
            return Err(invalid(
                "base.origin_xyz_m",
                format!(
                    "z must equal base.pedestal_height_m ({}) so the base stands on the pedestal, got {}",
                    base.pedestal_height_m, base.origin_xyz_m[2]
                ),
            ));
        }
        for (i, c) in base.capsules.iter().enumerate() {
            check_finite(&format!("base.capsules[{i}].a_m"), &c.a_m)?;
            check_finite(&format!("base.capsules[{i}].b_m"), &c.b_m)?;
            check_positive(&format!("base.capsules[{i}].radius_m"), c.radius_m)?;
        }

        if self.joints.len() != NUM_JOINTS {
            return Err(invalid(
                "joints",
                format!(
                    "must list exactly {NUM_JOINTS} joints, got {}",
                    self.joints.len()
                ),
            ));
        }
        for (i, j) in self.joints.iter().enumerate() {
            let f = |name: &str| format!("joints[{i}].{name}");
            if j.name.is_empty() {
                return Err(invalid(f("name"), "must not be empty"));
            }
            if self.joints[..i].iter().any(|k| k.name == j.name) {
                return Err(invalid(
                    f("name"),
                    format!("duplicate joint name {:?}", j.name),
                ));
            }
            check_finite(&f("origin_xyz_m"), &j.origin_xyz_m)?;
            check_finite(&f("origin_rpy_rad"), &j.origin_rpy_rad)?;
            check_finite(&f("axis"), &j.axis)?;
            let norm = j.axis.iter().map(|a| a * a).sum::<f64>().sqrt();
            if norm < 1e-9 {
                return Err(invalid(f("axis"), "must be a non-zero vector"));
            }
            check_finite(&f("lower_rad"), &[j.lower_rad])?;
            check_finite(&f("upper_rad"), &[j.upper_rad])?;
            if j.lower_rad >= j.upper_rad {
                return Err(invalid(
                    f("upper_rad"),
                    format!(
                        "must exceed lower_rad ({}), got {}",
                        j.lower_rad, j.upper_rad
                    ),
                ));
            }
            check_positive(&f("max_speed_rad_s"), j.max_speed_rad_s)?;
        }

        // The cell layout (WORKCELL.md) puts J1's axis on the world z axis.
        let j1 = &self.joints[0];
        let j1_xy = [
            base.origin_xyz_m[0] + j1.origin_xyz_m[0],
            base.origin_xyz_m[1] + j1.origin_xyz_m[1],
        ];
        let vertical = base.origin_rpy_rad.iter().all(|a| *a == 0.0)
            && j1.origin_rpy_rad.iter().all(|a| *a == 0.0)
            && j1.axis[0] == 0.0
            && j1.axis[1] == 0.0;
        if !vertical || j1_xy[0].abs() > 1e-9 || j1_xy[1].abs() > 1e-9 {
            return Err(invalid(
                "base.origin_xyz_m",
                format!(
                    "must put J1's axis vertical at world x = y = 0 (base xy = -joints[0].origin_xyz_m xy, \
                     no base or J1 rpy, J1 axis along z); J1 origin lands at ({:.6}, {:.6})",
                    j1_xy[0], j1_xy[1]
                ),
            ));
        }

        check_finite("flange.origin_xyz_m", &self.flange.origin_xyz_m)?;
        check_finite("flange.origin_rpy_rad", &self.flange.origin_rpy_rad)?;

        for (i, c) in self.capsules.iter().enumerate() {
            if self.joint_index(&c.rides_on).is_none() {
                return Err(invalid(
                    format!("capsules[{i}].rides_on"),
                    format!("names no joint: {:?}", c.rides_on),
                ));
            }
            check_finite(&format!("capsules[{i}].a_m"), &c.a_m)?;
            check_finite(&format!("capsules[{i}].b_m"), &c.b_m)?;
            check_positive(&format!("capsules[{i}].radius_m"), c.radius_m)?;
        }

        let wr = &self.working_range;
        check_finite("working_range.lower_rad", &wr.lower_rad)?;
        check_finite("working_range.upper_rad", &wr.upper_rad)?;
        for (i, j) in self.joints.iter().enumerate() {
            if wr.lower_rad[i] < j.lower_rad
                || wr.lower_rad[i] >= wr.upper_rad[i]
                || wr.upper_rad[i] > j.upper_rad
            {
                return Err(invalid(
                    format!("working_range.lower_rad[{i}]"),
                    format!(
                        "working range [{}, {}] of {} must be non-empty and inside its limits [{}, {}]",
                        wr.lower_rad[i], wr.upper_rad[i], j.name, j.lower_rad, j.upper_rad
                    ),
                ));
            }
        }

        check_finite("home.position_m", &self.home.position_m)?;
        check_finite("home.phi_rad", &[self.home.phi_rad])?;
        check_finite("home.seed_rad", &self.home.seed_rad)?;
        for (i, (q, j)) in self.home.seed_rad.iter().zip(&self.joints).enumerate() {
            if *q < wr.lower_rad[i] || *q > wr.upper_rad[i] {
                return Err(invalid(
                    format!("home.seed_rad[{i}]"),
                    format!(
                        "{q} is outside {}'s working range [{}, {}]",
                        j.name, wr.lower_rad[i], wr.upper_rad[i]
                    ),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_spec_loads_and_has_six_joints() {
        let spec = RobotSpec::default_m20id25();
        assert_eq!(spec.joints.len(), 6);
        assert_eq!(spec.joint_index("J3"), Some(2));
        // Data-sheet speed of J6 is 720 deg/s.
        assert!((spec.joints[5].max_speed_rad_s - 720f64.to_radians()).abs() < 1e-4);
    }

    #[test]
    fn unknown_field_is_refused() {
        let text = M20ID25_TOML.replace(
            "pedestal_height_m = 0.7747",
            "pedestal_height_m = 0.7747\nbogus = 1",
        );
        let err = RobotSpec::from_toml_str(&text).unwrap_err();
        assert!(err.to_string().contains("bogus"), "{err}");
    }

    #[test]
    fn bad_limit_names_the_field() {
        let text = M20ID25_TOML.replacen("upper_rad = 2.27", "upper_rad = -3.0", 1);
        let err = RobotSpec::from_toml_str(&text).unwrap_err();
        assert!(err.to_string().contains("joints[1].upper_rad"), "{err}");
    }

    #[test]
    fn misplaced_base_names_the_field() {
        let text = M20ID25_TOML.replace(
            "origin_xyz_m = [-0.27534, -0.16999, 0.7747]",
            "origin_xyz_m = [0.0, 0.0, 0.7747]",
        );
        let err = RobotSpec::from_toml_str(&text).unwrap_err();
        assert!(err.to_string().contains("base.origin_xyz_m"), "{err}");
    }

    #[test]
    fn unknown_capsule_joint_names_the_field() {
        let text = M20ID25_TOML.replacen("rides_on = \"J2\"", "rides_on = \"J9\"", 1);
        let err = RobotSpec::from_toml_str(&text).unwrap_err();
        assert!(err.to_string().contains("capsules[2].rides_on"), "{err}");
    }

}
