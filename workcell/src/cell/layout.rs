//! The cell's slots: where each pallet sits on the pick and place stacks, and the order in which
//! the original visited them (WORKCELL.md "Cell layout").

use crate::robot::Arm;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Where the stacks are (WORKCELL.md "Cell layout", facts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LayoutConfig {
    pub pallet_count: u32,
    /// Flange gripping target of pallet 0 on the pick stack (column 0, row 0, layer 0).
    pub pick_origin_m: [f64; 3],
    /// Flange target over the place slot of column 0, row 0, layer 0.
    pub place_origin_m: [f64; 3],
    /// Column pitch (x) and row pitch (y, signed: +y for pick, -y for place).
    pub column_pitch_m: f64,
    pub pick_row_pitch_m: f64,
    pub place_row_pitch_m: f64,
    /// Vertical distance between a pallet and the one nested on it (4.5 in).
    pub nesting_pitch_m: f64,
    /// Height of the stands' tray tops above the floor.
    pub pick_stand_top_m: f64,
    pub place_stand_top_m: f64,
    /// Visiting order within a layer, as `i mod 4` (the original's 0, 2, 3, 1).
    pub layer_order: [u32; 4],
    /// The pass-through point between the stacks used by the expert.
    pub pass_through_m: [f64; 3],
    /// Flange height over the pick stack that a held pallet is lifted to: the expert's "above
    /// the pick" waypoint and where place-phase episodes start (clears the full pick stack with a
    /// pallet hanging under the gripper). Lowered where the arm cannot reach it
    /// ([`within_reach_z`]).
    pub above_pick_z_m: f64,
    /// Height of the expert's approach over the place stack (lowered the same way).
    pub place_approach_z_m: f64,
    /// Where the flange starts each episode (tool down).
    pub home_m: [f64; 3],
}

impl Default for LayoutConfig {
    fn default() -> Self {
        Self {
            pallet_count: 20,
            pick_origin_m: [0.276225, 0.803275, 0.7343],
            place_origin_m: [0.27623, -0.875, 0.7624],
            column_pitch_m: 0.59055,
            pick_row_pitch_m: 0.6223,
            place_row_pitch_m: -0.6223,
            nesting_pitch_m: 0.1143,
            pick_stand_top_m: 0.53,
            place_stand_top_m: 0.53,
            layer_order: [0, 2, 3, 1],
            pass_through_m: [1.0, 0.0, 2.03],
            above_pick_z_m: 1.75,
            place_approach_z_m: 2.0,
            home_m: [1.0, 0.0, 1.6],
        }
    }
}


/// Layer, column and row of pallet `i` (layer 0 at the bottom).
pub fn slot_indices(i: u32) -> (u32, u32, u32) {
    (i / 4, i % 2, (i / 2) % 2)
}

/// Flange gripping target of pallet `i` on the pick stack (nominal, without pose noise).
pub fn pick_target(layout: &LayoutConfig, i: u32) -> Vector3<f64> {
    let (l, c, r) = slot_indices(i);
    let o = layout.pick_origin_m;
    Vector3::new(
        o[0] + layout.column_pitch_m * c as f64,
        o[1] + layout.pick_row_pitch_m * r as f64,
        o[2] + layout.nesting_pitch_m * l as f64,
    )
}

/// Layer on the place stack that pallet `i` goes to: the order reverses, so the top pick layer
/// goes to the bottom place layer.
pub fn place_layer(layout: &LayoutConfig, i: u32) -> u32 {
    let layers = layout.pallet_count / 4;
    layers - 1 - i / 4
}

/// Flange target over the place slot of pallet `i` (the release point).
pub fn place_target(layout: &LayoutConfig, i: u32) -> Vector3<f64> {
    let (_, c, r) = slot_indices(i);
    let m = place_layer(layout, i);
    let o = layout.place_origin_m;
    Vector3::new(
        o[0] + layout.column_pitch_m * c as f64,
        o[1] + layout.place_row_pitch_m * r as f64,
        o[2] + layout.nesting_pitch_m * m as f64,
    )
}

/// Pose of the underside centre of pallet `i` seated on the pick stack.
pub fn pick_seat(layout: &LayoutConfig, i: u32) -> Vector3<f64> {
    let t = pick_target(layout, i);
    let (l, _, _) = slot_indices(i);
    Vector3::new(t.x, t.y, layout.pick_stand_top_m + layout.nesting_pitch_m * l as f64)
}

/// Pose of the underside centre of pallet `i` seated on the place stack.
pub fn place_seat(layout: &LayoutConfig, i: u32) -> Vector3<f64> {
    let t = place_target(layout, i);
    let m = place_layer(layout, i);
    Vector3::new(t.x, t.y, layout.place_stand_top_m + layout.nesting_pitch_m * m as f64)
}

/// Height of the release point above the seat: the pallet is let go this high and drops into
/// the nest (28 mm with the facts of the layout).
pub fn place_drop_m(layout: &LayoutConfig, grip_height_above_bottom_m: f64) -> f64 {
    place_target(layout, 0).z - place_seat(layout, 0).z - grip_height_above_bottom_m
}

/// How far below the arm's tool-down reach the high waypoints stay.
pub const REACH_MARGIN_M: f64 = 0.05;

/// Flange height `z` over (x, y), lowered to [`REACH_MARGIN_M`] under the arm's tool-down reach
/// there where that is lower (over the far corner column a raised flange is out of reach).
/// `floor_z_m` is where the reach search starts, the target's own height.
pub fn within_reach_z(arm: &Arm, x_m: f64, y_m: f64, floor_z_m: f64, z: f64) -> f64 {
    match arm.max_tool_down_height_m(x_m, y_m, 0.0, floor_z_m) {
        Some(top) => z.min(top - REACH_MARGIN_M),
        None => z,
    }
}

/// The visiting order: top layer first, within a layer `i mod 4` in `layer_order`.
pub fn visiting_order(layout: &LayoutConfig) -> Vec<u32> {
    let layers = layout.pallet_count / 4;
    (0..layers)
        .rev()
        .flat_map(|l| layout.layer_order.iter().map(move |m| l * 4 + m))
        .collect()
}

/// Where each pallet is when `active` is the next to move: those visited before it are on the
/// place stack, the rest (the active one included) on the pick stack.
pub fn pallets_already_placed(layout: &LayoutConfig, active: u32) -> Vec<bool> {
    let order = visiting_order(layout);
    let pos = order.iter().position(|&i| i == active).expect("active pallet in the order");
    let mut placed = vec![false; layout.pallet_count as usize];
    for &i in &order[..pos] {
        placed[i as usize] = true;
    }
    placed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_match_the_facts() {
        let l = LayoutConfig::default();
        // Pallet 19: layer 4, column 1, row 1.
        let t = pick_target(&l, 19);
        assert!((t - Vector3::new(0.276225 + 0.59055, 0.803275 + 0.6223, 0.7343 + 4.0 * 0.1143)).norm() < 1e-12);
        // The top pick layer goes to the bottom place layer.
        assert_eq!(place_layer(&l, 19), 0);
        assert_eq!(place_layer(&l, 0), 4);
        let p = place_target(&l, 3);
        assert!((p - Vector3::new(0.27623 + 0.59055, -0.875 - 0.6223, 0.7624 + 4.0 * 0.1143)).norm() < 1e-12);
    }

    #[test]
    fn visiting_order_is_top_down_in_layer_order() {
        let l = LayoutConfig::default();
        let order = visiting_order(&l);
        assert_eq!(&order[..5], &[16, 18, 19, 17, 12]);
        assert_eq!(order.len(), 20);
        let placed = pallets_already_placed(&l, 12);
        assert_eq!(placed.iter().filter(|&&p| p).count(), 4);
        assert!(placed[16] && placed[17] && !placed[12] && !placed[0]);
    }
}
