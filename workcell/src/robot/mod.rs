//! The robot arm: its description (`spec`), kinematics and IK (`kinematics`), and the Cartesian
//! motion controller with the joint drive under it (`controller`). Pure nalgebra, no physics:
//! the workcell places the link colliders at `Arm::joint_frames`.

mod controller;
mod kinematics;
mod spec;

pub use controller::{ArmDrive, CartesianController, ControllerLimits, DriveConfig};
pub use kinematics::{
    Arm, ArmError, BaseCapsule, DlsParams, IkError, IkOptions, IkSolution, JointRange, JointVector,
    LinkCapsule, phi_of, pose_error, tool_down_pose, tool_down_rotation, tool_tilt_rad,
};
pub use spec::{
    BaseCapsuleSpec, BaseSpec, CapsuleSpec, FlangeSpec, HomeSpec, JointSpec, NUM_JOINTS, RobotSpec,
    SpecError, WorkingRangeSpec,
};
