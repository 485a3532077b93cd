//! A 3-D replay of one episode as plain data: what the bodies are (boxes, cylinders, capsules and
//! spheres in their own frames, named and kinded) and each body's pose at every control step.
//! `trace::trace_episode` fills it in from the workcell, inside a `render::RenderTrace`;
//! `glb` writes it as glTF 2.0 binary (`pnp render --glb FILE`). This file knows nothing of the
//! workcell.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid pose: translation (m) and a unit quaternion in glTF's order `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose { translation: [0.0; 3], rotation: [0.0, 0.0, 0.0, 1.0] };

    pub fn from_isometry(iso: &Isometry3<f64>) -> Pose {
        let t = iso.translation.vector;
        let q = iso.rotation.coords; // nalgebra stores [i, j, k, w]
        Pose { translation: [t.x, t.y, t.z], rotation: [q[0], q[1], q[2], q[3]] }
    }

    pub fn to_isometry(&self) -> Isometry3<f64> {
        let [x, y, z, w] = self.rotation;
        Isometry3::from_parts(Translation3::from(Vector3::from(self.translation)), UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)))
    }
}

/// A solid of a body's shape, in the body's frame (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Solid {
    Cuboid { centre: [f64; 3], half_extents: [f64; 3] },
    /// A closed cylinder from `a` to `b`.
    Cylinder { a: [f64; 3], b: [f64; 3], radius_m: f64 },
    Capsule { a: [f64; 3], b: [f64; 3], radius_m: f64 },
    Sphere { centre: [f64; 3], radius_m: f64 },
}

/// What a body is (the node's `extras.kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyKind {
    /// The robot's base (fixed) or one of its moving links.
    Link,
    Palm,
    Finger,
    Pallet,
    /// The active pallet's pick or place target of the flange (a small sphere).
    Target,
    Stand,
    /// The contact-force marker: a unit sphere, scaled each step to
    /// [`force_marker_radius_m`] of that step's contact force.
    ForceMarker,
}

impl BodyKind {
    pub fn label(self) -> &'static str {
        match self {
            BodyKind::Link => "link",
            BodyKind::Palm => "palm",
            BodyKind::Finger => "finger",
            BodyKind::Pallet => "pallet",
            BodyKind::Target => "target",
            BodyKind::Stand => "stand",
            BodyKind::ForceMarker => "marker",
        }
    }
}

/// The gripper's state at a step (the replay's `extras.grip`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GripPhase {
    #[default]
    Open,
    Closing,
    /// Holding the active pallet.
    Engaged,
    /// Closed on nothing (or at the wrong height).
    Failed,
    Opening,
}

impl GripPhase {
    pub fn label(self) -> &'static str {
        match self {
            GripPhase::Open => "open",
            GripPhase::Closing => "closing",
            GripPhase::Engaged => "engaged",
            GripPhase::Failed => "failed",
            GripPhase::Opening => "opening",
        }
    }
}

/// One body of the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayBody {
    pub name: String,
    pub kind: BodyKind,
    /// Base colour, linear RGBA (alpha below 1 is drawn blended).
    pub colour: [f32; 4],
    pub solids: Vec<Solid>,
    /// Moves during the episode: gets animation channels. A body that does not keeps its pose of
    /// the first step.
    pub animated: bool,
    /// Free-form facts for the node's `extras` (besides `kind`), e.g. a pallet's index.
    pub extras: serde_json::Map<String, serde_json::Value>,
}

/// The 3-D state of one control step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReplayStep {
    /// World pose of each body, in the order of [`Replay::bodies`].
    pub poses: Vec<Pose>,
    pub joints_rad: [f64; 6],
    pub grip: GripPhase,
    /// Each finger's stroke (0 open).
    pub finger_strokes_m: [f64; 3],
}

/// The bodies of the cell and their poses at every step (empty when not recorded).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Replay {
    pub bodies: Vec<ReplayBody>,
    /// One per entry of [`RenderTrace::steps`].
    pub steps: Vec<ReplayStep>,
}

/// Radius of the contact-force marker for a contact force (N): 0 without contact, 5 cm at
/// 100 N, approaching 15 cm.
pub fn force_marker_radius_m(force_n: f64) -> f64 {
    let f = force_n.max(0.0);
    0.15 * f / (f + 200.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_round_trip_through_isometries() {
        let iso = Isometry3::new(Vector3::new(0.5, -1.0, 2.0), Vector3::new(0.3, -0.7, 1.1));
        let back = Pose::from_isometry(&iso).to_isometry();
        assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&iso.rotation) < 1e-12);
    }

    #[test]
    fn the_force_marker_grows_with_the_force() {
        assert_eq!(force_marker_radius_m(0.0), 0.0);
        assert!((force_marker_radius_m(100.0) - 0.05).abs() < 1e-12);
        assert!(force_marker_radius_m(1e6) < 0.15);
        assert!(force_marker_radius_m(500.0) > force_marker_radius_m(100.0));
    }
}
