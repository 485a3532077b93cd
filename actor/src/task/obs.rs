//! Observation layouts built from named features (WORKCELL.md "Observation and action").
//!
//! - `thesis`: the 8 values of eq. 3.1, [x, y, z, phi, k, e_pick, e_place, active pallet];
//! - `thesis+target`: those plus the current setpoint x, y, z (what the original code fed);
//! - `contact`: the thesis's future work (1): plus the active pallet's displacement over the last
//!   few steps and the gripper's contact normal force.

use pnp_common::ObsLayout;

pub const LAYOUT_NAMES: [&str; 3] = ["thesis", "thesis+target", "contact"];

/// One scalar of the observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    EeX,
    EeY,
    EeZ,
    EePhi,
    Stage,
    EPick,
    EPlace,
    ActivePallet,
    SetpointX,
    SetpointY,
    SetpointZ,
    PalletDx,
    PalletDy,
    PalletDz,
    GripperForce,
}

impl Feature {
    pub fn name(self) -> &'static str {
        match self {
            Feature::EeX => "ee_x",
            Feature::EeY => "ee_y",
            Feature::EeZ => "ee_z",
            Feature::EePhi => "ee_phi",
            Feature::Stage => "stage",
            Feature::EPick => "e_pick",
            Feature::EPlace => "e_place",
            Feature::ActivePallet => "active_pallet",
            Feature::SetpointX => "setpoint_x",
            Feature::SetpointY => "setpoint_y",
            Feature::SetpointZ => "setpoint_z",
            Feature::PalletDx => "pallet_dx",
            Feature::PalletDy => "pallet_dy",
            Feature::PalletDz => "pallet_dz",
            Feature::GripperForce => "gripper_force_kn",
        }
    }
}

const THESIS: [Feature; 8] = [
    Feature::EeX,
    Feature::EeY,
    Feature::EeZ,
    Feature::EePhi,
    Feature::Stage,
    Feature::EPick,
    Feature::EPlace,
    Feature::ActivePallet,
];

/// The features of a named layout, in order.
pub fn features(name: &str) -> Option<Vec<Feature>> {
    let mut f = THESIS.to_vec();
    match name {
        "thesis" => {}
        "thesis+target" => f.extend([Feature::SetpointX, Feature::SetpointY, Feature::SetpointZ]),
        "contact" => f.extend([
            Feature::SetpointX,
            Feature::SetpointY,
            Feature::SetpointZ,
            Feature::PalletDx,
            Feature::PalletDy,
            Feature::PalletDz,
            Feature::GripperForce,
        ]),
        _ => return None,
    }
    Some(f)
}

/// The layout (names and hash) of a named preset.
pub fn layout(name: &str) -> Option<ObsLayout> {
    let f = features(name)?;
    let names: Vec<&str> = f.iter().map(|x| x.name()).collect();
    Some(ObsLayout::new(name, &names))
}

/// The raw signals an observation is assembled from.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Signals {
    pub ee: [f64; 3],
    pub phi: f64,
    pub stage: u8,
    pub e_pick: f64,
    pub e_place: f64,
    pub active: u32,
    pub setpoint: [f64; 3],
    pub pallet_displacement: [f64; 3],
    pub gripper_force_n: f64,
}

/// Writes the observation for `features` into `out` (no allocation).
pub fn write(features: &[Feature], s: &Signals, out: &mut [f32]) {
    debug_assert_eq!(features.len(), out.len());
    for (o, f) in out.iter_mut().zip(features) {
        *o = match f {
            Feature::EeX => s.ee[0],
            Feature::EeY => s.ee[1],
            Feature::EeZ => s.ee[2],
            Feature::EePhi => s.phi,
            Feature::Stage => s.stage as f64,
            Feature::EPick => s.e_pick,
            Feature::EPlace => s.e_place,
            Feature::ActivePallet => s.active as f64,
            Feature::SetpointX => s.setpoint[0],
            Feature::SetpointY => s.setpoint[1],
            Feature::SetpointZ => s.setpoint[2],
            Feature::PalletDx => s.pallet_displacement[0],
            Feature::PalletDy => s.pallet_displacement[1],
            Feature::PalletDz => s.pallet_displacement[2],
            Feature::GripperForce => s.gripper_force_n / 1000.0,
        } as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_have_the_documented_sizes_and_distinct_hashes() {
        let t = layout("thesis").unwrap();
        let tt = layout("thesis+target").unwrap();
        let c = layout("contact").unwrap();
        assert_eq!((t.dim(), tt.dim(), c.dim()), (8, 11, 15));
        assert_ne!(t.hash(), tt.hash());
        assert_ne!(tt.hash(), c.hash());
        assert!(layout("nope").is_none());
    }
}
