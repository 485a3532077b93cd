//! 3-D replays of one episode as glTF 2.0 binary (`.glb`, `pnp render --glb FILE`): the robot's
//! links, the palm and the three fingers, every pallet, the stands, the pick and place targets
//! and a contact-force marker, with one animation that moves them step by step.
//!
//! Like [`crate::render`], the input is plain data: a [`RenderTrace`] with its
//! [`crate::replay::Replay`].
//!
//! What the file holds (`docs/replays.md`):
//! - one root node, `cell`, that turns the cell's z-up world into glTF's y-up, and under it one
//!   node per body, named (`base`, `J1`..`J6`, `palm`, `finger0`..`finger2`, `pallet00`..,
//!   `pick_target`, `place_target`, `pick_stand`, `place_stand`, `contact_force`), each with
//!   `extras.kind` (`link`, `palm`, `finger`, `pallet`, `target`, `stand`, `marker`);
//! - one animation, `episode`, with one keyframe per control step (keyframe k at k * dt: the
//!   state after the episode's step k + 1): translation and rotation of every moving body, and
//!   the scale of `contact_force`, a red sphere at the pads whose radius grows with the contact
//!   force ([`force_marker_radius_m`]);
//! - per-step arrays in the animation's `extras`: stage, gripper state, fingers closed, contact
//!   force, joint angles, finger strokes, flange and controller target; the scene's `extras`
//!   hold the title, the control period and the events.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use gltf::json;
use json::validation::Checked::Valid;
use json::validation::USize64;
use nalgebra::Vector3;

use crate::render::{RenderError, RenderTrace};
use crate::replay::{BodyKind, Solid, force_marker_radius_m};

/// The marker's scale where the force is zero: glTF allows 0, but some viewers invert the node
/// matrix.
const MIN_MARKER_SCALE: f64 = 1e-4;

/// The root node's rotation: the cell's +z (up) to glTF's +y, a quarter turn about x.
const Z_UP_TO_Y_UP: [f32; 4] = [-std::f32::consts::FRAC_1_SQRT_2, 0.0, 0.0, std::f32::consts::FRAC_1_SQRT_2];

/// Writes `trace`'s replay to `path` as `.glb`.
pub fn write_glb(trace: &RenderTrace, path: &Path) -> Result<(), RenderError> {
    let bytes = glb_bytes(trace)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RenderError::Io { path: dir.to_path_buf(), source })?;
    }
    std::fs::write(path, bytes).map_err(|source| RenderError::Io { path: path.to_path_buf(), source })
}

fn validate(trace: &RenderTrace) -> Result<(), RenderError> {
    let r = &trace.replay;
    if trace.steps.is_empty() {
        return Err(RenderError::EmptyTrace);
    }
    if r.bodies.is_empty() || r.steps.len() != trace.steps.len() {
        return Err(RenderError::InvalidTrace(format!("the replay has {} bodies and {} steps for {} trace steps", r.bodies.len(), r.steps.len(), trace.steps.len())));
    }
    if let Some((k, s)) = r.steps.iter().enumerate().find(|(_, s)| s.poses.len() != r.bodies.len()) {
        return Err(RenderError::InvalidTrace(format!("replay step {k} has {} poses for {} bodies", s.poses.len(), r.bodies.len())));
    }
    if !(trace.dt_s > 0.0) {
        return Err(RenderError::InvalidTrace(format!("control period {}", trace.dt_s)));
    }
    let finite = r.steps.iter().flat_map(|s| s.poses.iter()).all(|p| p.translation.iter().chain(&p.rotation).all(|x| x.is_finite()));
    if !finite {
        return Err(RenderError::InvalidTrace("a replay pose is not finite".into()));
    }
    Ok(())
}

/// The `.glb` file's bytes.
pub fn glb_bytes(trace: &RenderTrace) -> Result<Vec<u8>, RenderError> {
    validate(trace)?;
    let r = &trace.replay;
    let n = trace.steps.len();
    let mut b = Builder::new();

    // Meshes, shared between bodies of the same shape and colour (the idle pallets).
    let mut meshes: Vec<(Vec<Solid>, [f32; 4], json::Index<json::Mesh>)> = Vec::new();
    let mut nodes = Vec::with_capacity(r.bodies.len());
    for (j, body) in r.bodies.iter().enumerate() {
        let mesh = match meshes.iter().find(|(s, c, _)| *s == body.solids && *c == body.colour) {
            Some((_, _, m)) => *m,
            None => {
                let m = b.mesh(&body.name, &body.solids, body.colour);
                meshes.push((body.solids.clone(), body.colour, m));
                m
            }
        };
        let p = r.steps[0].poses[j];
        let scale = (body.kind == BodyKind::ForceMarker).then(|| [marker_scale(trace.steps[0].contact_force_n) as f32; 3]);
        let mut extras = body.extras.clone();
        extras.insert("kind".into(), body.kind.label().into());
        nodes.push(b.root.push(json::Node {
            mesh: Some(mesh),
            name: Some(body.name.clone()),
            translation: Some(p.translation.map(|x| x as f32)),
            rotation: Some(json::scene::UnitQuaternion(p.rotation.map(|x| x as f32))),
            scale,
            extras: raw(&serde_json::Value::Object(extras)),
            ..Default::default()
        }));
    }
    let cell = b.root.push(json::Node {
        name: Some("cell".into()),
        rotation: Some(json::scene::UnitQuaternion(Z_UP_TO_Y_UP)),
        children: Some(nodes.clone()),
        extras: raw(&serde_json::json!({ "kind": "root", "note": "the cell's world frame (m, z up), turned to glTF's y up" })),
        ..Default::default()
    });

    // The animation: one keyframe per step.
    let times: Vec<f32> = (0..n).map(|k| (k as f64 * trace.dt_s) as f32).collect();
    let input = b.accessor(&times, json::accessor::Type::Scalar, true, None, "time_s");
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    let mut channel = |samplers: &mut Vec<json::animation::Sampler>, node: json::Index<json::Node>, path: json::animation::Property, output| {
        samplers.push(json::animation::Sampler { input, interpolation: Valid(json::animation::Interpolation::Linear), output, extensions: None, extras: None });
        channels.push(json::animation::Channel {
            sampler: json::Index::new(samplers.len() as u32 - 1),
            target: json::animation::Target { node, path: Valid(path), extensions: None, extras: None },
            extensions: None,
            extras: None,
        });
    };
    for (j, body) in r.bodies.iter().enumerate().filter(|(_, b)| b.animated) {
        let translations: Vec<f32> = r.steps.iter().flat_map(|s| s.poses[j].translation.map(|x| x as f32)).collect();
        // Consecutive quaternions on the same hemisphere, so that interpolation takes the short way.
        let mut rotations: Vec<f32> = Vec::with_capacity(4 * n);
        let mut last = [0.0f64, 0.0, 0.0, 1.0];
        for s in &r.steps {
            let mut q = s.poses[j].rotation;
            if q.iter().zip(&last).map(|(a, b)| a * b).sum::<f64>() < 0.0 {
                q = q.map(|x| -x);
            }
            rotations.extend(q.map(|x| x as f32));
            last = q;
        }
        let t = b.accessor(&translations, json::accessor::Type::Vec3, false, None, &format!("{}_translation", body.name));
        channel(&mut samplers, nodes[j], json::animation::Property::Translation, t);
        if body.kind == BodyKind::ForceMarker {
            let scales: Vec<f32> = trace.steps.iter().flat_map(|s| [marker_scale(s.contact_force_n) as f32; 3]).collect();
            let s = b.accessor(&scales, json::accessor::Type::Vec3, false, None, &format!("{}_scale", body.name));
            channel(&mut samplers, nodes[j], json::animation::Property::Scale, s);
        } else {
            let q = b.accessor(&rotations, json::accessor::Type::Vec4, false, None, &format!("{}_rotation", body.name));
            channel(&mut samplers, nodes[j], json::animation::Property::Rotation, q);
        }
    }
    let per_step = serde_json::json!({
        "steps": n,
        "dt_s": trace.dt_s,
        "stage": trace.steps.iter().map(|s| s.stage).collect::<Vec<_>>(),
        "grip": r.steps.iter().map(|s| s.grip.label()).collect::<Vec<_>>(),
        "gripper_closed": trace.steps.iter().map(|s| s.gripper_closed).collect::<Vec<_>>(),
        "contact_force_n": trace.steps.iter().map(|s| s.contact_force_n as f32).collect::<Vec<_>>(),
        "joints_rad": r.steps.iter().map(|s| s.joints_rad.map(|x| x as f32)).collect::<Vec<_>>(),
        "finger_strokes_m": r.steps.iter().map(|s| s.finger_strokes_m.map(|x| x as f32)).collect::<Vec<_>>(),
        "flange_m": trace.steps.iter().map(|s| s.flange.map(|x| x as f32)).collect::<Vec<_>>(),
        "target_m": trace.steps.iter().map(|s| s.target.map(|x| x as f32)).collect::<Vec<_>>(),
    });
    b.root.push(json::Animation { name: Some("episode".into()), channels, samplers, extensions: None, extras: raw(&per_step) });

    let scene = b.root.push(json::Scene {
        name: Some(trace.title.clone()),
        nodes: vec![cell],
        extensions: None,
        extras: raw(&serde_json::json!({
            "title": trace.title,
            "dt_s": trace.dt_s,
            "steps": n,
            "keyframes": "keyframe k (time k * dt_s) is the state after step k + 1 of the episode",
            "events": trace.events.iter().map(|(k, e)| serde_json::json!({ "step": k, "event": e })).collect::<Vec<_>>(),
            "active_pick_m": trace.active_pick,
            "active_place_m": trace.active_place,
        })),
    });
    b.root.scene = Some(scene);
    b.finish()
}

fn marker_scale(force_n: f64) -> f64 {
    force_marker_radius_m(force_n).max(MIN_MARKER_SCALE)
}

fn raw(v: &serde_json::Value) -> Option<Box<serde_json::value::RawValue>> {
    Some(serde_json::value::RawValue::from_string(v.to_string()).expect("a serde_json value is valid JSON"))
}

/// The glTF document and its one binary buffer, filled together.
struct Builder {
    root: json::Root,
    bin: Vec<u8>,
    buffer: json::Index<json::Buffer>,
    materials: Vec<([f32; 4], json::Index<json::Material>)>,
}

impl Builder {
    fn new() -> Self {
        let mut root = json::Root { asset: json::Asset { generator: Some(format!("pnp {}", env!("CARGO_PKG_VERSION"))), version: "2.0".into(), ..Default::default() }, ..Default::default() };
        let buffer = root.push(json::Buffer { byte_length: USize64(0), name: None, uri: None, extensions: None, extras: None });
        Self { root, bin: Vec::new(), buffer, materials: Vec::new() }
    }

    /// A buffer view over `bytes`, appended at a 4-byte boundary.
    fn view(&mut self, bytes: &[u8], target: Option<json::buffer::Target>) -> json::Index<json::buffer::View> {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.root.push(json::buffer::View {
            buffer: self.buffer,
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Valid),
            extensions: None,
            extras: None,
        })
    }

    /// An f32 accessor of `type_` elements (`data` holds them flat); with `bounds`, its per
    /// component min and max (required for positions and animation inputs).
    fn accessor(&mut self, data: &[f32], type_: json::accessor::Type, bounds: bool, target: Option<json::buffer::Target>, name: &str) -> json::Index<json::Accessor> {
        let width = type_.multiplicity();
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        let view = self.view(&bytes, target);
        let (min, max) = if bounds {
            let mut lo = vec![f32::INFINITY; width];
            let mut hi = vec![f32::NEG_INFINITY; width];
            for e in data.chunks(width) {
                for (i, &x) in e.iter().enumerate() {
                    lo[i] = lo[i].min(x);
                    hi[i] = hi[i].max(x);
                }
            }
            (Some(serde_json::json!(lo)), Some(serde_json::json!(hi)))
        } else {
            (None, None)
        };
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(data.len() / width),
            component_type: Valid(json::accessor::GenericComponentType(json::accessor::ComponentType::F32)),
            type_: Valid(type_),
            min,
            max,
            name: Some(name.into()),
            normalized: false,
            sparse: None,
            extensions: None,
            extras: None,
        })
    }

    fn material(&mut self, colour: [f32; 4]) -> json::Index<json::Material> {
        if let Some((_, m)) = self.materials.iter().find(|(c, _)| *c == colour) {
            return *m;
        }
        let m = self.root.push(json::Material {
            pbr_metallic_roughness: json::material::PbrMetallicRoughness {
                base_color_factor: json::material::PbrBaseColorFactor(colour),
                metallic_factor: json::material::StrengthFactor(0.1),
                roughness_factor: json::material::StrengthFactor(0.7),
                ..Default::default()
            },
            alpha_mode: Valid(if colour[3] < 1.0 { json::material::AlphaMode::Blend } else { json::material::AlphaMode::Opaque }),
            ..Default::default()
        });
        self.materials.push((colour, m));
        m
    }

    fn mesh(&mut self, name: &str, solids: &[Solid], colour: [f32; 4]) -> json::Index<json::Mesh> {
        let mut m = MeshData::default();
        for s in solids {
            m.push(s);
        }
        let positions: Vec<f32> = m.positions.iter().flatten().copied().collect();
        let normals: Vec<f32> = m.normals.iter().flatten().copied().collect();
        let pos = self.accessor(&positions, json::accessor::Type::Vec3, true, Some(json::buffer::Target::ArrayBuffer), &format!("{name}_positions"));
        let nor = self.accessor(&normals, json::accessor::Type::Vec3, false, Some(json::buffer::Target::ArrayBuffer), &format!("{name}_normals"));
        let bytes: Vec<u8> = m.indices.iter().flat_map(|i| i.to_le_bytes()).collect();
        let view = self.view(&bytes, Some(json::buffer::Target::ElementArrayBuffer));
        let indices = self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(m.indices.len()),
            component_type: Valid(json::accessor::GenericComponentType(json::accessor::ComponentType::U32)),
            type_: Valid(json::accessor::Type::Scalar),
            min: None,
            max: None,
            name: Some(format!("{name}_indices")),
            normalized: false,
            sparse: None,
            extensions: None,
            extras: None,
        });
        let material = self.material(colour);
        let attributes = BTreeMap::from([(Valid(json::mesh::Semantic::Positions), pos), (Valid(json::mesh::Semantic::Normals), nor)]);
        self.root.push(json::Mesh {
            name: Some(name.into()),
            primitives: vec![json::mesh::Primitive { attributes, indices: Some(indices), material: Some(material), mode: Valid(json::mesh::Mode::Triangles), targets: None, extensions: None, extras: None }],
            weights: None,
            extensions: None,
            extras: None,
        })
    }

    fn finish(mut self) -> Result<Vec<u8>, RenderError> {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        self.root.buffers[self.buffer.value()].byte_length = USize64::from(self.bin.len());
        let json = json::serialize::to_vec(&self.root).map_err(|e| RenderError::InvalidTrace(format!("serialising the glTF document: {e}")))?;
        let glb = gltf::binary::Glb {
            header: gltf::binary::Header { magic: *b"glTF", version: 2, length: 0 },
            json: Cow::Owned(json),
            bin: Some(Cow::Owned(self.bin)),
        };
        glb.to_vec().map_err(|e| RenderError::InvalidTrace(format!("writing the glb: {e}")))
    }
}

/// Triangles of a body's solids (counter-clockwise seen from outside, as glTF wants).
#[derive(Default)]
struct MeshData {
    positions: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
    indices: Vec<u32>,
}

const SEGMENTS: usize = 24;
const SPHERE_RINGS: usize = 10;

impl MeshData {
    fn push(&mut self, s: &Solid) {
        match *s {
            Solid::Cuboid { centre, half_extents } => self.cuboid(Vector3::from(centre), Vector3::from(half_extents)),
            Solid::Cylinder { a, b, radius_m } => self.cylinder(Vector3::from(a), Vector3::from(b), radius_m, true),
            Solid::Capsule { a, b, radius_m } => {
                self.cylinder(Vector3::from(a), Vector3::from(b), radius_m, false);
                self.sphere(Vector3::from(a), radius_m);
                self.sphere(Vector3::from(b), radius_m);
            }
            Solid::Sphere { centre, radius_m } => self.sphere(Vector3::from(centre), radius_m),
        }
    }

    fn vertex(&mut self, p: Vector3<f64>, n: Vector3<f64>) -> u32 {
        self.positions.push([p.x as f32, p.y as f32, p.z as f32]);
        self.normals.push([n.x as f32, n.y as f32, n.z as f32]);
        self.positions.len() as u32 - 1
    }

    fn cuboid(&mut self, c: Vector3<f64>, h: Vector3<f64>) {
        for k in 0..3 {
            let (ku, kv) = ((k + 1) % 3, (k + 2) % 3);
            for s in [-1.0, 1.0] {
                let mut n = Vector3::zeros();
                n[k] = s;
                let corner = |du: f64, dv: f64| {
                    let mut p = c;
                    p[k] += s * h[k];
                    p[ku] += du * h[ku];
                    p[kv] += dv * h[kv];
                    p
                };
                // Counter-clockwise about e_ku x e_kv = e_k; reversed on the -e_k face.
                let mut quad = [corner(-1.0, -1.0), corner(1.0, -1.0), corner(1.0, 1.0), corner(-1.0, 1.0)];
                if s < 0.0 {
                    quad.reverse();
                }
                let i: Vec<u32> = quad.iter().map(|&p| self.vertex(p, n)).collect();
                self.indices.extend([i[0], i[1], i[2], i[0], i[2], i[3]]);
            }
        }
    }

    /// A cylinder's side from `a` to `b`, with its end caps if `caps`.
    fn cylinder(&mut self, a: Vector3<f64>, b: Vector3<f64>, r: f64, caps: bool) {
        let Some(d) = (b - a).try_normalize(1e-12) else { return };
        let w = if d.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let u = (w - d * w.dot(&d)).normalize();
        let v = d.cross(&u); // u x v = d
        let ring = |i: usize| {
            let t = i as f64 * std::f64::consts::TAU / SEGMENTS as f64;
            u * t.cos() + v * t.sin()
        };
        let base = self.positions.len() as u32;
        for i in 0..=SEGMENTS {
            let n = ring(i);
            self.vertex(a + n * r, n);
            self.vertex(b + n * r, n);
        }
        for i in 0..SEGMENTS as u32 {
            let (a0, b0, a1, b1) = (base + 2 * i, base + 2 * i + 1, base + 2 * i + 2, base + 2 * i + 3);
            self.indices.extend([a0, a1, b0, b0, a1, b1]);
        }
        if caps {
            for (centre, n) in [(a, -d), (b, d)] {
                let c = self.vertex(centre, n);
                let first = self.positions.len() as u32;
                for i in 0..=SEGMENTS {
                    self.vertex(centre + ring(i) * r, n);
                }
                for i in 0..SEGMENTS as u32 {
                    let (p, q) = (first + i, first + i + 1);
                    // Counter-clockwise about +d on the b cap, about -d on the a cap.
                    if n.dot(&d) > 0.0 { self.indices.extend([c, p, q]) } else { self.indices.extend([c, q, p]) }
                }
            }
        }
    }

    fn sphere(&mut self, c: Vector3<f64>, r: f64) {
        let base = self.positions.len() as u32;
        let cols = SEGMENTS as u32 + 1;
        for j in 0..=SPHERE_RINGS {
            let theta = j as f64 * std::f64::consts::PI / SPHERE_RINGS as f64;
            for i in 0..=SEGMENTS {
                let phi = i as f64 * std::f64::consts::TAU / SEGMENTS as f64;
                let n = Vector3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos());
                self.vertex(c + n * r, n);
            }
        }
        let at = |j: usize, i: u32| base + j as u32 * cols + i;
        for j in 0..SPHERE_RINGS {
            for i in 0..SEGMENTS as u32 {
                // Down the meridian, then along the parallel: outward. The pole rows' degenerate
                // triangles are left out.
                if j > 0 {
                    self.indices.extend([at(j, i), at(j + 1, i), at(j, i + 1)]);
                }
                if j + 1 < SPHERE_RINGS {
                    self.indices.extend([at(j, i + 1), at(j + 1, i), at(j + 1, i + 1)]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every triangle's winding agrees with its vertices' normals (it faces outward).
    #[test]
    fn solids_face_outward() {
        for s in [
            Solid::Cuboid { centre: [0.1, -0.2, 0.3], half_extents: [0.1, 0.2, 0.05] },
            Solid::Cylinder { a: [0.0, 0.0, 0.0], b: [0.3, 0.1, 0.5], radius_m: 0.05 },
            Solid::Capsule { a: [1.0, 0.0, 0.0], b: [1.0, 0.0, 0.4], radius_m: 0.1 },
            Solid::Sphere { centre: [0.0, 2.0, 0.0], radius_m: 0.2 },
        ] {
            let mut m = MeshData::default();
            m.push(&s);
            assert!(!m.indices.is_empty());
            for t in m.indices.chunks(3) {
                let p = |i: u32| Vector3::from(m.positions[i as usize].map(f64::from));
                let face = (p(t[1]) - p(t[0])).cross(&(p(t[2]) - p(t[0])));
                assert!(face.norm() > 0.0, "{s:?}: a degenerate triangle");
                let n: Vector3<f64> = t.iter().map(|&i| Vector3::from(m.normals[i as usize].map(f64::from))).sum();
                assert!(face.dot(&n) > 0.0, "{s:?}: a triangle faces inward");
            }
        }
    }
}
