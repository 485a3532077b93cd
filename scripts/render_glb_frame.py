#!/usr/bin/env python3
"""Draws one frame of a `pnp render --glb` replay to a PNG, headless, and prints a JSON summary.

    python scripts/render_glb_frame.py REPLAY.glb --frame K|grip|release|last --out FRAME.png
                                       [--view iso|front|side|top] [--around gripper|cell] [--xray pallet] [--dpi 110]

The file is read on its own terms, as any glTF viewer would: the GLB chunks, the accessors, the
node tree from the scene's roots (the root node `cell` turns the cell's z up into glTF's y up),
and the animation's samplers at keyframe K (no interpolation: K is a step). The drawing turns
glTF's y up back to z up for matplotlib. With trimesh installed the file is also loaded by
trimesh, as a check that a common loader accepts it.

`--frame grip` and `--frame release` pick the step of the scene's `grip` and
`released in tolerance` events (`extras.events`). The summary has the file's node and keyframe
counts and the frame's stage, gripper state, contact force and joint angles (from the
animation's `extras`).
"""

import argparse
import json
import struct
import sys

import numpy as np

COMPONENTS = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def read_glb(path):
    data = open(path, "rb").read()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2 or length != len(data):
        raise SystemExit(f"{path}: not a glTF 2.0 binary (magic {magic}, version {version}, length {length} of {len(data)})")
    chunks, off = {}, 12
    while off < len(data):
        n, kind = struct.unpack_from("<I4s", data, off)
        chunks[kind] = data[off + 8 : off + 8 + n]
        off += 8 + n
    return json.loads(chunks[b"JSON"]), chunks.get(b"BIN\x00", b"")


def accessor(doc, bin_, i):
    a = doc["accessors"][i]
    v = doc["bufferViews"][a["bufferView"]]
    if v.get("byteStride"):
        raise SystemExit("strided buffer views are not handled here")
    dt = COMPONENTS[a["componentType"]]
    w = WIDTH[a["type"]]
    start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
    out = np.frombuffer(bin_, dtype=dt, count=a["count"] * w, offset=start)
    return out.reshape(a["count"], w) if w > 1 else out


def quat_matrix(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def trs(t, r, s):
    m = np.eye(4)
    m[:3, :3] = quat_matrix(r) @ np.diag(s)
    m[:3, 3] = t
    return m


def node_trs(doc, bin_, frame):
    """Each node's (translation, rotation, scale) at keyframe `frame` of the first animation."""
    out = []
    for n in doc["nodes"]:
        out.append([list(n.get("translation", [0, 0, 0])), list(n.get("rotation", [0, 0, 0, 1])), list(n.get("scale", [1, 1, 1]))])
    keyframes = set()
    for anim in doc.get("animations", [])[:1]:
        for ch in anim["channels"]:
            s = anim["samplers"][ch["sampler"]]
            vals = accessor(doc, bin_, s["output"])
            keyframes.add(len(accessor(doc, bin_, s["input"])))
            keyframes.add(len(vals))
            slot = {"translation": 0, "rotation": 1, "scale": 2}[ch["target"]["path"]]
            out[ch["target"]["node"]][slot] = list(vals[frame])
    return out, keyframes


def world_matrices(doc, local):
    world = {}

    def walk(i, parent):
        m = parent @ trs(*local[i])
        world[i] = m
        for c in doc["nodes"][i].get("children", []):
            walk(c, m)

    for root in doc["scenes"][doc.get("scene", 0)]["nodes"]:
        walk(root, np.eye(4))
    return world


def triangles(doc, bin_, world, xray=()):
    """World-space triangles (n, 3, 3) and their RGBA colours (n, 4); bodies whose
    `extras.kind` is in `xray` at a fifth of their opacity."""
    tris, cols = [], []
    for i, m in world.items():
        node = doc["nodes"][i]
        if "mesh" not in node:
            continue
        fade = 0.2 if node.get("extras", {}).get("kind") in xray else 1.0
        for p in doc["meshes"][node["mesh"]]["primitives"]:
            pos = accessor(doc, bin_, p["attributes"]["POSITION"]).astype(float)
            idx = accessor(doc, bin_, p["indices"]).astype(int)
            pw = pos @ m[:3, :3].T + m[:3, 3]
            t = pw[idx.reshape(-1, 3)]
            rgba = doc["materials"][p["material"]]["pbrMetallicRoughness"].get("baseColorFactor", [1, 1, 1, 1])
            tris.append(t)
            cols.append(np.tile(np.array(rgba) * [1, 1, 1, fade], (len(t), 1)))
    return np.concatenate(tris), np.concatenate(cols)


VIEWS = {"iso": (24, 35), "front": (8, 0), "side": (5, 90), "top": (89, 0)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("glb")
    ap.add_argument("--frame", default="0", help="a step index, or grip, release, last")
    ap.add_argument("--out", required=True)
    ap.add_argument("--view", default="iso", choices=sorted(VIEWS))
    ap.add_argument("--around", default="cell", choices=["cell", "gripper"])
    ap.add_argument("--dpi", type=int, default=110)
    ap.add_argument("--xray", default="", help="node kinds drawn see-through, comma-separated (pallet, link, ...)")
    args = ap.parse_args()

    doc, bin_ = read_glb(args.glb)
    scene_extras = doc["scenes"][doc.get("scene", 0)].get("extras", {})
    steps = doc["animations"][0]["extras"]
    n = steps["steps"]
    events = {e["event"]: e["step"] for e in reversed(scene_extras.get("events", []))}
    names = {"grip": "grip", "release": "released in tolerance"}
    if args.frame in names:
        if names[args.frame] not in events:
            raise SystemExit(f"no {names[args.frame]!r} event in {sorted(events)}")
        frame = events[names[args.frame]]
    elif args.frame == "last":
        frame = n - 1
    else:
        frame = int(args.frame)
    if not 0 <= frame < n:
        raise SystemExit(f"frame {frame} outside 0..{n - 1}")

    local, keyframes = node_trs(doc, bin_, frame)
    world = world_matrices(doc, local)
    tris, cols = triangles(doc, bin_, world, xray=[k for k in args.xray.split(",") if k])
    # glTF's y up back to the cell's z up: (x, y, z)_gltf = (x, z, -y)_cell.
    tris = np.stack([tris[..., 0], -tris[..., 2], tris[..., 1]], axis=-1)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    light = np.array([0.4, 0.3, 0.85])
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.clip(normals @ light, 0, 1)
    fc = cols.copy()
    fc[:, :3] *= shade[:, None]

    node_index = {nd.get("name"): i for i, nd in enumerate(doc["nodes"])}
    if args.around == "gripper":
        c = world[node_index["palm"]][:3, 3]
        c = np.array([c[0], -c[2], c[1]]) + [0, 0, -0.15]
        half = 0.35
    else:
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        c, half = (lo + hi) / 2, (hi - lo).max() / 2

    fig = plt.figure(figsize=(10, 8), dpi=args.dpi)
    ax = fig.add_subplot(projection="3d")
    # Triangles past the axes' limits are left out (what a zoomed view crops).
    ax.add_collection3d(Poly3DCollection(tris, facecolors=fc, edgecolors="none", axlim_clip=True))
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_zlim(c[2] - half, c[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(*VIEWS[args.view])
    force = steps["contact_force_n"][frame]
    ax.set_title(
        f"{scene_extras.get('title', args.glb)}\nstep {frame} of {n} (t = {frame * steps['dt_s']:.2f} s) · stage {steps['stage'][frame]}"
        f" · gripper {steps['grip'][frame]} · contact force {force:.0f} N",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(args.out)

    summary = {
        "nodes": len(doc["nodes"]),
        "meshes": len(doc["meshes"]),
        "channels": len(doc["animations"][0]["channels"]),
        "keyframes": sorted(keyframes),
        "steps": n,
        "frame": frame,
        "stage": steps["stage"][frame],
        "grip": steps["grip"][frame],
        "contact_force_n": force,
        "joints_rad": steps["joints_rad"][frame],
        "palm_m": [float(x) for x in (np.array([1, 0, 0, 0, 0, -1, 0, 1, 0]).reshape(3, 3) @ world[node_index["palm"]][:3, 3])],
        "triangles": int(len(tris)),
        "png": args.out,
    }
    try:
        import trimesh
    except ImportError:
        trimesh = None
    if trimesh is not None:
        scene = trimesh.load(args.glb, force="scene")
        summary["trimesh_geometries"] = len(scene.geometry)
        summary["trimesh_nodes"] = len(scene.graph.nodes_geometry)
    json.dump(summary, sys.stdout)
    print()


if __name__ == "__main__":
    main()
