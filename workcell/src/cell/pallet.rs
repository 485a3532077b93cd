//! Pallet geometry: a base plate, four walls that form the nest, the tapered lower band that
//! enters the nest of the pallet below, and the boss the gripper closes on. The local frame's
//! origin is the centre of the pallet's underside, z up.
//!
//! Nesting works the way the real pallets do: the band of the upper pallet hangs inside the walls
//! of the lower one (with `band_clearance_m` per side, and a draft of `band_taper_m` that guides
//! it in), and the upper base plate rests on the lower wall tops, so the pitch is exactly
//! `wall_top - band_height`.

use crate::config::{PalletConfig, WearConfig};
use rand::Rng;
use rapier3d::prelude::*;

/// One nesting-noise sphere in the pallet's local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NestSphere {
    pub centre: [f64; 3],
    pub radius_m: f64,
}

/// The shape of a pallet in a stack (shared by all of them: the shape is immutable): its band's
/// corners relieved by `band_corner_relief_m` (see `pallet_parts`).
pub fn stacked_pallet_shape(p: &PalletConfig, nesting_pitch_m: f64) -> SharedShape {
    SharedShape::compound(pallet_parts(p, nesting_pitch_m, p.band_corner_relief_m))
}

/// The active pallet's shape: the band with square corners, and the episode's nesting-noise
/// spheres (none in `smooth`), in one compound. The corners stay square on the pallet whose
/// seat is measured, so relieving the stacked pallets' corners for speed leaves the physics of
/// the seat as it was. One collider instead of one per sphere: a single pair with the nest below
/// (one BVH traversal, and the sphere contacts on a band face are clustered with that face's
/// other contacts) instead of up to 60 ball-compound pairs, each with its own manifold and
/// constraint.
pub fn active_pallet_shape(p: &PalletConfig, nesting_pitch_m: f64, spheres: &[NestSphere]) -> SharedShape {
    let mut parts = pallet_parts(p, nesting_pitch_m, 0.0);
    parts.extend(spheres.iter().map(|s| {
        let [x, y, z] = s.centre;
        (Pose::from_translation(Vector::new(x as Real, y as Real, z as Real)), SharedShape::ball(s.radius_m as Real))
    }));
    SharedShape::compound(parts)
}

/// The sub-shapes of the pallet, in its local frame.
///
/// Each band wall stops `relief` short of the band's outer corners, so it meets only the nest
/// wall it faces: with square corners, both ends of every band wall lie within the contact
/// prediction distance of the two nest walls beside it (1 mm of clearance), and half of a nested
/// pair's 16 sub-shape pairs are those corners, each with its own manifold. The walls still
/// overlap inside the corner, so the band stays a closed ring.
fn pallet_parts(p: &PalletConfig, nesting_pitch_m: f64, relief: f64) -> Vec<(Pose, SharedShape)> {
    let h = p.band_height_m;
    let (fx, fy) = (p.footprint_m[0] / 2.0, p.footprint_m[1] / 2.0);
    let (bx, by) = band_half_extents(p);
    let (t, tp, th) = (p.band_thickness_m, p.band_taper_m, p.band_taper_height_m.clamp(1e-4, p.band_height_m));
    let v = |x: f64, y: f64, z: f64| Vector::new(x as Real, y as Real, z as Real);
    let mut parts: Vec<(Pose, SharedShape)> = Vec::with_capacity(10);

    // The band: four walls, each with a lead-in chamfer at the bottom of its outer face,
    // straight above it, and a vertical inner face. Each is described in its own axes (`across`
    // from the centre to its outer face, `along` that face) and mapped into the pallet's frame
    // by `to_xyz`.
    let band_wall = |across: f64, along: f64, to_xyz: &dyn Fn(f64, f64, f64) -> Vector| -> SharedShape {
        let reach = along - relief; // the outer face stops short of the corners
        let low = along - relief.max(tp); // and its lower edge, set in by the chamfer
        let pts = [
            to_xyz(across, -reach, h),
            to_xyz(across, reach, h),
            to_xyz(across, -reach, th),
            to_xyz(across, reach, th),
            to_xyz(across - tp, -low, 0.0),
            to_xyz(across - tp, low, 0.0),
            to_xyz(across - t, -(along - t), h),
            to_xyz(across - t, along - t, h),
            to_xyz(across - t, -(along - t), 0.0),
            to_xyz(across - t, along - t, 0.0),
        ];
        SharedShape::convex_hull(&pts).expect("band wall hull")
    };
    for sx in [-1.0, 1.0] {
        parts.push((Pose::IDENTITY, band_wall(bx, by, &|a, b, z| v(sx * a, b, z))));
    }
    for sy in [-1.0, 1.0] {
        parts.push((Pose::IDENTITY, band_wall(by, bx, &|a, b, z| v(b, sy * a, z))));
    }

    // The base plate over the whole footprint.
    let bt = p.base_plate_thickness_m;
    parts.push((
        Pose::from_translation(v(0.0, 0.0, h + bt / 2.0)),
        SharedShape::cuboid(fx as Real, fy as Real, (bt / 2.0) as Real),
    ));

    // The walls of the nest, from the plate up to the wall top.
    let (z0, z1) = (h + bt, p.wall_top_m(nesting_pitch_m));
    let (wt, wh) = (p.wall_thickness_m, (z1 - z0) / 2.0);
    let zc = (z0 + z1) / 2.0;
    for sx in [-1.0, 1.0] {
        parts.push((
            Pose::from_translation(v(sx * (fx - wt / 2.0), 0.0, zc)),
            SharedShape::cuboid((wt / 2.0) as Real, fy as Real, wh as Real),
        ));
    }
    for sy in [-1.0, 1.0] {
        parts.push((
            Pose::from_translation(v(0.0, sy * (fy - wt / 2.0), zc)),
            SharedShape::cuboid((fx - wt) as Real, (wt / 2.0) as Real, wh as Real),
        ));
    }

    // The boss, a vertical cylinder on the plate (parry's cylinders stand on y: turn it to z).
    let r = p.boss_diameter_m / 2.0;
    parts.push((
        Pose::from_parts(v(0.0, 0.0, z0 + p.boss_height_m / 2.0), Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2)),
        SharedShape::cylinder((p.boss_height_m / 2.0) as Real, r as Real),
    ));
    parts
}

/// Half extents of the band's outer face at its top.
pub fn band_half_extents(p: &PalletConfig) -> (f64, f64) {
    let inner = |f: f64| f / 2.0 - p.wall_thickness_m;
    (inner(p.footprint_m[0]) - p.band_clearance_m, inner(p.footprint_m[1]) - p.band_clearance_m)
}

/// How far the band's outer face is set in at height `z` above the underside (the chamfer).
pub fn band_inset_m(p: &PalletConfig, z: f64) -> f64 {
    let th = p.band_taper_height_m.clamp(1e-4, p.band_height_m);
    p.band_taper_m * (1.0 - z / th).max(0.0)
}

/// Height of the boss's top above the underside.
pub fn boss_top_m(p: &PalletConfig) -> f64 {
    p.band_height_m + p.base_plate_thickness_m + p.boss_height_m
}

/// Draws the nesting-noise spheres of one episode (thesis 3.2, Figure 3.2): each on a random band
/// wall, at a random position with `sphere_edge_margin_m` from the wall's edges, protruding
/// `sphere_protrusion_m` out of the wall's outer face, where they meet the nest of the pallet
/// below.
pub fn sample_nest_spheres(p: &PalletConfig, w: &WearConfig, rng: &mut impl Rng) -> Vec<NestSphere> {
    let (bx, by) = band_half_extents(p);
    let h = p.band_height_m;
    let m = w.sphere_edge_margin_m;
    let uniform = |rng: &mut dyn rand::RngCore, lo: f64, hi: f64| if hi > lo { rng.random_range(lo..hi) } else { lo };
    (0..w.sphere_count)
        .map(|_| {
            let wall = rng.random_range(0..4u32);
            let radius = uniform(rng, w.sphere_radius_m[0], w.sphere_radius_m[1]);
            let protrusion = uniform(rng, w.sphere_protrusion_m[0], w.sphere_protrusion_m[1]);
            let z = if h > 2.0 * m { uniform(rng, m, h - m) } else { h / 2.0 };
            // Outer face at height z, between the tapered bottom and the top.
            let inset = band_inset_m(p, z);
            let half_len = if wall < 2 { by } else { bx } - inset;
            let s = uniform(rng, -(half_len - m).max(0.0), (half_len - m).max(0.0));
            let face = if wall < 2 { bx } else { by } - inset;
            let d = face + protrusion - radius; // centre inside the wall, cap protruding
            let sign = if wall % 2 == 0 { 1.0 } else { -1.0 };
            let centre = if wall < 2 { [sign * d, s, z] } else { [s, sign * d, z] };
            NestSphere { centre, radius_m: radius }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn spheres_protrude_within_bounds() {
        let p = PalletConfig::default();
        let w = WearConfig { sphere_count: 200, ..WearConfig::default() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let spheres = sample_nest_spheres(&p, &w, &mut rng);
        assert_eq!(spheres.len(), 200);
        let (bx, by) = band_half_extents(&p);
        for s in &spheres {
            let [x, y, z] = s.centre;
            assert!(z >= w.sphere_edge_margin_m - 1e-12 && z <= p.band_height_m - w.sphere_edge_margin_m + 1e-12);
            let inset = band_inset_m(&p, z);
            // Outermost point of the sphere past the face, along the face's normal.
            let out = (x.abs() + s.radius_m - (bx - inset)).max(y.abs() + s.radius_m - (by - inset));
            assert!(out >= -1e-12 && out <= w.sphere_protrusion_m[1] + 1e-12, "protrusion {out}");
        }
    }
}
