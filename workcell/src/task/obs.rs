//! Observation layouts built from named features (WORKCELL.md "Observation and action").
//!
//! - `thesis`: the 8 values of eq. 3.1, [x, y, z, phi, k, e_pick, e_place, active pallet];
//! - `thesis+target`: those plus the current setpoint x, y, z (what the original code fed) and
//!   the holding state (the thesis's k = 1 means "gripped"; the stage flag stays 1 after a drop,
//!   so a learned policy could not tell carrying from not carrying without it);
//! - `contact`: `thesis+target` plus the thesis's future work (1): the active pallet's
//!   displacement over the last few steps and the gripper's contact normal force;
//! - `sensing`: `thesis+target` plus what a real cell senses: the held pallet's offset from a
//!   centred grip (the centric fingers' positions give it; a wrist camera would too), the
//!   gripper's normal force and the forbidden-contact force N_t (eq. 3.9), each with a sensor's
//!   noise (`task.sensor_noise`); and, for precision where it matters, the error to the setpoint
//!   per axis (clipped to 25 cm) and the commanded target's offset from the flange (the servo's
//!   lag, clipped to 10 cm), both from the robot's own state;
//! - `vision`: `sensing` plus a camera over the pick stack: the active pallet's column offset
//!   from its nominal pose (x, y), read once per episode with the camera's noise. The blind
//!   expert's pick misses when that offset nears the fingers' capture range (harsh's 15 mm).
//!
//! A layout name may end in `:scaled`: each feature is then mapped by a fixed affine map,
//! (raw - offset) / scale, to about [-1, 1] (positions by the workspace, errors by 2 m, the
//! pallet index by its range). The map is part of each feature's name (`ee_x~0.6~0.6`), so it
//! is stored with the layout in every dataset, reward net and checkpoint, and it changes the
//! layout's hash: scaled and raw data are never mixed.

use pnp_common::ObsLayout;

pub const LAYOUT_NAMES: [&str; 5] = ["thesis", "thesis+target", "contact", "sensing", "vision"];

/// The suffix that turns on the fixed affine input scaling.
pub const SCALED_SUFFIX: &str = ":scaled";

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
    Gripped,
    PalletDx,
    PalletDy,
    PalletDz,
    GripperForce,
    HeldDx,
    HeldDy,
    HeldDz,
    ContactForce,
    ToSetpointX,
    ToSetpointY,
    ToSetpointZ,
    CommandX,
    CommandY,
    CommandZ,
    PickDx,
    PickDy,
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
            Feature::Gripped => "gripped",
            Feature::PalletDx => "pallet_dx",
            Feature::PalletDy => "pallet_dy",
            Feature::PalletDz => "pallet_dz",
            Feature::GripperForce => "gripper_force_kn",
            Feature::HeldDx => "held_dx",
            Feature::HeldDy => "held_dy",
            Feature::HeldDz => "held_dz",
            Feature::ContactForce => "contact_force_kn",
            Feature::ToSetpointX => "to_setpoint_x",
            Feature::ToSetpointY => "to_setpoint_y",
            Feature::ToSetpointZ => "to_setpoint_z",
            Feature::CommandX => "command_dx",
            Feature::CommandY => "command_dy",
            Feature::CommandZ => "command_dz",
            Feature::PickDx => "pick_dx",
            Feature::PickDy => "pick_dy",
        }
    }

    /// The fixed affine map of the `:scaled` layouts, `(offset, scale)`: positions by the
    /// default workspace (x 0..1.2, y -1.7..1.7, z 0.6..2.1 m), phi by pi, errors by 2 m, the
    /// pallet index by 0..19, the held offset by 2 cm, forces by 1 kN.
    pub fn affine(self) -> (f64, f64) {
        match self {
            Feature::EeX | Feature::SetpointX => (0.6, 0.6),
            Feature::EeY | Feature::SetpointY => (0.0, 1.7),
            Feature::EeZ | Feature::SetpointZ => (1.35, 0.75),
            Feature::EePhi => (0.0, std::f64::consts::PI),
            Feature::Stage => (1.0, 1.0),
            Feature::EPick | Feature::EPlace => (1.0, 1.0),
            Feature::ActivePallet => (9.5, 9.5),
            Feature::Gripped => (0.5, 0.5),
            Feature::PalletDx | Feature::PalletDy | Feature::PalletDz => (0.0, 0.02),
            Feature::HeldDx | Feature::HeldDy | Feature::HeldDz => (0.0, 0.02),
            Feature::PickDx | Feature::PickDy => (0.0, 0.02),
            // Already in kN in the raw layouts.
            Feature::GripperForce | Feature::ContactForce => (0.0, 1.0),
            Feature::ToSetpointX | Feature::ToSetpointY | Feature::ToSetpointZ => (0.0, TO_SETPOINT_CLIP_M),
            Feature::CommandX | Feature::CommandY | Feature::CommandZ => (0.0, COMMAND_CLIP_M),
        }
    }
}

/// The error to the setpoint is clipped to this (m) per axis: within it, where precision
/// matters, a millimetre is a visible step of the input; beyond it only the direction counts.
pub const TO_SETPOINT_CLIP_M: f64 = 0.25;
/// The commanded flange target's offset from the flange (the servo's lag), clipped to this (m).
pub const COMMAND_CLIP_M: f64 = 0.1;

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

/// One layout's features and whether they are scaled.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    pub list: Vec<Feature>,
    pub scaled: bool,
}

impl Features {
    pub fn len(&self) -> usize {
        self.list.len()
    }
    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }
}

/// Splits `sensing:scaled` into the preset and the scaling flag.
pub fn parse_name(name: &str) -> (&str, bool) {
    match name.strip_suffix(SCALED_SUFFIX) {
        Some(base) => (base, true),
        None => (name, false),
    }
}

/// Whether `name` is a known layout (`thesis`, ..., optionally with `:scaled`).
pub fn is_known(name: &str) -> bool {
    LAYOUT_NAMES.contains(&parse_name(name).0)
}

/// The features of a named layout, in order.
pub fn features(name: &str) -> Option<Features> {
    let (base, scaled) = parse_name(name);
    let mut f = THESIS.to_vec();
    let target = [Feature::SetpointX, Feature::SetpointY, Feature::SetpointZ, Feature::Gripped];
    match base {
        "thesis" => {}
        "thesis+target" => f.extend(target),
        "contact" => {
            f.extend(target);
            f.extend([Feature::PalletDx, Feature::PalletDy, Feature::PalletDz, Feature::GripperForce]);
        }
        "sensing" | "vision" => {
            f.extend(target);
            f.extend([Feature::HeldDx, Feature::HeldDy, Feature::HeldDz, Feature::GripperForce, Feature::ContactForce]);
            f.extend([Feature::ToSetpointX, Feature::ToSetpointY, Feature::ToSetpointZ, Feature::CommandX, Feature::CommandY, Feature::CommandZ]);
            if base == "vision" {
                f.extend([Feature::PickDx, Feature::PickDy]);
            }
        }
        _ => return None,
    }
    Some(Features { list: f, scaled })
}

/// The layout (names and hash) of a named preset. Scaled features carry their map in the name.
pub fn layout(name: &str) -> Option<ObsLayout> {
    let f = features(name)?;
    let names: Vec<String> = f
        .list
        .iter()
        .map(|x| {
            if f.scaled {
                let (o, s) = x.affine();
                format!("{}~{o}~{s}", x.name())
            } else {
                x.name().to_string()
            }
        })
        .collect();
    let refs: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
    Some(ObsLayout::new(name, &refs))
}

/// The raw signals an observation is assembled from (sensed values already carry their noise).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Signals {
    pub ee: [f64; 3],
    pub phi: f64,
    pub stage: u8,
    pub e_pick: f64,
    pub e_place: f64,
    pub active: u32,
    pub setpoint: [f64; 3],
    pub gripped: bool,
    pub pallet_displacement: [f64; 3],
    pub gripper_force_n: f64,
    /// The held pallet's offset from a centred grip (zero when nothing is held).
    pub held_offset: [f64; 3],
    pub contact_force_n: f64,
    /// The flange target the controller was last commanded (a robot controller knows it).
    pub command: [f64; 3],
    /// The stack camera's reading of the active pallet's pick column offset (x, y).
    pub pick_offset: [f64; 2],
}

/// The raw value of one feature.
pub fn raw(f: Feature, s: &Signals) -> f64 {
    match f {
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
        Feature::Gripped => s.gripped as u8 as f64,
        Feature::PalletDx => s.pallet_displacement[0],
        Feature::PalletDy => s.pallet_displacement[1],
        Feature::PalletDz => s.pallet_displacement[2],
        Feature::GripperForce => s.gripper_force_n / 1000.0,
        Feature::HeldDx => s.held_offset[0],
        Feature::HeldDy => s.held_offset[1],
        Feature::HeldDz => s.held_offset[2],
        Feature::ContactForce => s.contact_force_n / 1000.0,
        Feature::ToSetpointX => (s.setpoint[0] - s.ee[0]).clamp(-TO_SETPOINT_CLIP_M, TO_SETPOINT_CLIP_M),
        Feature::ToSetpointY => (s.setpoint[1] - s.ee[1]).clamp(-TO_SETPOINT_CLIP_M, TO_SETPOINT_CLIP_M),
        Feature::ToSetpointZ => (s.setpoint[2] - s.ee[2]).clamp(-TO_SETPOINT_CLIP_M, TO_SETPOINT_CLIP_M),
        Feature::CommandX => (s.command[0] - s.ee[0]).clamp(-COMMAND_CLIP_M, COMMAND_CLIP_M),
        Feature::CommandY => (s.command[1] - s.ee[1]).clamp(-COMMAND_CLIP_M, COMMAND_CLIP_M),
        Feature::CommandZ => (s.command[2] - s.ee[2]).clamp(-COMMAND_CLIP_M, COMMAND_CLIP_M),
        Feature::PickDx => s.pick_offset[0],
        Feature::PickDy => s.pick_offset[1],
    }
}

/// The flange position (m) an observation of `features` holds: ee_x, ee_y, ee_z, unscaled
/// (every layout begins with them). Exact to f32's precision, since they carry no sensor noise.
pub fn flange_position(features: &Features, obs: &[f32]) -> [f64; 3] {
    debug_assert_eq!(features.list[..3], [Feature::EeX, Feature::EeY, Feature::EeZ]);
    std::array::from_fn(|i| {
        let f = features.list[i];
        let v = obs[i] as f64;
        if features.scaled {
            let (off, scale) = f.affine();
            v * scale + off
        } else {
            v
        }
    })
}

/// Writes the observation for `features` into `out` (no allocation).
pub fn write(features: &Features, s: &Signals, out: &mut [f32]) {
    debug_assert_eq!(features.len(), out.len());
    for (o, &f) in out.iter_mut().zip(&features.list) {
        let x = raw(f, s);
        *o = if features.scaled {
            let (off, scale) = f.affine();
            (x - off) / scale
        } else {
            x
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
        let s = layout("sensing").unwrap();
        let v = layout("vision").unwrap();
        assert_eq!((t.dim(), tt.dim(), c.dim(), s.dim(), v.dim()), (8, 12, 16, 23, 25));
        assert_ne!(t.hash(), tt.hash());
        assert_ne!(tt.hash(), c.hash());
        assert_ne!(c.hash(), s.hash());
        assert_ne!(s.hash(), v.hash());
        assert_eq!(&v.features[23..], &["pick_dx", "pick_dy"]);
        assert!(layout("nope").is_none());
        assert!(layout("nope:scaled").is_none());
    }

    #[test]
    fn scaling_is_part_of_the_layout_and_maps_the_workspace_to_unit_range() {
        let raw_l = layout("sensing").unwrap();
        let scaled = layout("sensing:scaled").unwrap();
        assert_eq!(raw_l.dim(), scaled.dim());
        assert_ne!(raw_l.hash(), scaled.hash(), "scaling must change the hash");
        assert_eq!(scaled.features[0], "ee_x~0.6~0.6");
        let f = features("sensing:scaled").unwrap();
        let s = Signals { ee: [1.2, -1.7, 0.6], active: 19, gripped: true, ..Default::default() };
        let mut out = vec![0f32; f.len()];
        write(&f, &s, &mut out);
        assert_eq!(&out[..3], &[1.0, -1.0, -1.0]);
        assert_eq!(out[7], 1.0);
        assert_eq!(out[11], 1.0, "gripped maps to +1");
    }
}
