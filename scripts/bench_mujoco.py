"""pnp's workcell beside a MuJoCo model of the same cell, stepped the same way, in one run.

  python scripts/bench_mujoco.py --pnp PATH_TO_PNP [--steps 12000] [--rounds 4] [--json]
  python scripts/bench_mujoco.py --write-model assets/mujoco/pnp_cell.xml   # the MJCF only

Each round runs `taskset -c 0 PNP bench env --steps N --k 1 --json` (rapier, scenario `worn`)
and then the MuJoCo cell for the same N env steps on the same core (this process pins itself to
it), alternating, so that both sides see the same machine. The MuJoCo side is measured twice per
round: with MuJoCo's defaults (no sleeping), and with its sleeping enabled (pnp lets resting
pallets sleep, and the MuJoCo used here, 4.2.0, can too).

The MuJoCo model is generated here from the project's own numbers: `assets/robot/*.toml` (the
arm), the defaults in `workcell/src/config.rs` and `workcell/src/cell/layout.rs` with the scenario's
`assets/scenarios/worn.toml` on top (layout, pallet, gripper, motion, timing, wear), and the finger servo's constants in
`workcell/src/cell/workcell.rs`. Numbers that the project keeps as literals in code are hard-coded
below with the name of the file they come from. docs/workcell.md, "Against MuJoCo", says what the
model holds and how it differs from pnp's cell.

How the MuJoCo cell is stepped (as `workcell/src/bench.rs` steps pnp's):
- the same random walk, bit for bit (pnp's ChaCha8 streams are reproduced here): the 4 target
  coordinates in [-1, 1] each move by U(-0.1, 0.1) per env step, the grip command flips with
  probability 0.02 per step, a fresh walk each episode;
- the same action space: an absolute tool-down flange target over the same workspace, moved by
  the same speed- and acceleration-limited Cartesian controller, turned into joint targets by a
  tool-down inverse kinematics (closed form, J4 = 0, the branch pnp's working range keeps);
- the same fixed 600-step episodes with the same seeds, each reset to the home pose with pnp's
  draws: the active pallet, the pallets visited before it on the place stack, `worn`'s pose
  noise, frictions and 60 nesting spheres on the active pallet;
- 10 `mj_step` per env step at 1/240 s (one `mj_step(..., nstep=10)` call), joint targets set
  once per env step and ramped linearly over it by MuJoCo's own integrator actuators;
- the time counted is the whole loop (resets, statistics), as pnp's bench counts it.
"""

import argparse
import json
import math
import os
import re
import statistics
import struct
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = "worn"


# ---- the project's numbers ----------------------------------------------------------------

def _rust_value(text):
    """A Rust literal from a Default impl as a Python value; None for what is not a number."""
    t = text.strip()
    t = re.sub(r"std::f64::consts::PI", "math.pi", t)
    t = re.sub(r"std::f64::consts::FRAC_PI_2", "(math.pi/2)", t)
    t = re.sub(r"(\d+(?:\.\d+)?)_f64\.to_radians\(\)", r"math.radians(\1)", t)
    t = re.sub(r"(\d)_f64", r"\1", t)
    if re.fullmatch(r"\"[^\"]*\"\.into\(\)", t):
        return t.split('"')[1]
    if t in ("true", "false"):
        return t == "true"
    if not re.fullmatch(r"[-+*/().,\[\]\s\deE_a-z]*", t.replace("math.", "")):
        return None
    try:
        return eval(t, {"__builtins__": {}, "math": math})  # numbers, lists and math.* only
    except Exception:
        return None


def _split_top(body):
    """Splits `a: x, b: [1, 2], c: f(y)` on the commas outside brackets."""
    parts, depth, cur = [], 0, ""
    for ch in body:
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur)
    return parts


def rust_defaults(path):
    """{struct: {field: value}} from the `impl Default for X { fn default() -> Self { X {..} } }`
    blocks of a Rust file (numeric, boolean and string fields; the rest is left out)."""
    text = Path(path).read_text()
    text = re.sub(r"//[^\n]*", "", text)
    out = {}
    for m in re.finditer(r"impl Default for (\w+) \{\s*fn default\(\) -> Self \{\s*(?:Self|\1) \{", text):
        i, depth = m.end(), 1
        start = i
        while depth:
            depth += {"{": 1, "}": -1}.get(text[i], 0)
            i += 1
        fields = {}
        for part in _split_top(text[start:i - 1]):
            if ":" not in part or part.strip().startswith(".."):
                continue
            name, val = part.split(":", 1)
            v = _rust_value(val)
            if v is not None:
                fields[name.strip()] = v
        out[m.group(1)] = fields
    return out


def rust_const(path, name):
    m = re.search(rf"const {name}: \w+ = ([^;]+);", Path(path).read_text())
    return float(m.group(1))


def project_config(root=ROOT, scenario=SCENARIO):
    """The workcell config of `scenario` (the defaults in config.rs and cell/layout.rs, then the
    preset file), the robot spec and the constants this model needs."""
    d = rust_defaults(root / "workcell/src/config.rs") | rust_defaults(root / "workcell/src/cell/layout.rs")
    sections = {"timing": "TimingConfig", "layout": "LayoutConfig", "pallet": "PalletConfig",
                "gripper": "GripperConfig", "motion": "MotionConfig", "wear": "WearConfig",
                "solver": "SolverConfig", "task": "TaskConfig"}
    cfg = {k: dict(d[v]) for k, v in sections.items()}
    preset = tomllib.loads((root / f"assets/scenarios/{scenario}.toml").read_text())
    for sec, vals in preset.items():
        if isinstance(vals, dict):
            cfg[sec].update(vals)
    ctl = rust_defaults(root / "workcell/src/robot/controller.rs")
    cfg["controller"] = ctl["ControllerLimits"]
    cfg["drive"] = ctl["DriveConfig"]
    wc = root / "workcell/src/cell/workcell.rs"
    cfg["finger_servo"] = {"stiffness_n_m": rust_const(wc, "FINGER_STIFFNESS_N_M"),
                           "damping_n_s_m": rust_const(wc, "FINGER_DAMPING_N_S_M")}
    robot = tomllib.loads((root / "assets/robot/fanuc_m20id25.toml").read_text())
    return cfg, robot


# ---- layout (workcell/src/cell/layout.rs) ---------------------------------------------------

def slot_indices(i):
    return i // 4, i % 2, (i // 2) % 2


def pick_target(L, i):
    l, c, r = slot_indices(i)
    o = L["pick_origin_m"]
    return [o[0] + L["column_pitch_m"] * c, o[1] + L["pick_row_pitch_m"] * r, o[2] + L["nesting_pitch_m"] * l]


def place_layer(L, i):
    return L["pallet_count"] // 4 - 1 - i // 4


def place_target(L, i):
    _, c, r = slot_indices(i)
    o = L["place_origin_m"]
    return [o[0] + L["column_pitch_m"] * c, o[1] + L["place_row_pitch_m"] * r, o[2] + L["nesting_pitch_m"] * place_layer(L, i)]


def pick_seat(L, i):
    t = pick_target(L, i)
    return [t[0], t[1], L["pick_stand_top_m"] + L["nesting_pitch_m"] * slot_indices(i)[0]]


def place_seat(L, i):
    t = place_target(L, i)
    return [t[0], t[1], L["place_stand_top_m"] + L["nesting_pitch_m"] * place_layer(L, i)]


def pallets_already_placed(L, active):
    layers = L["pallet_count"] // 4
    order = [l * 4 + m for l in reversed(range(layers)) for m in L["layer_order"]]
    return set(order[:order.index(active)])


# ---- the MJCF -----------------------------------------------------------------------------

# Collision bits, as workcell/src/cell/parts.rs `groups`: the arm and gripper touch neither each
# other nor the pedestal; the pedestal touches only pallets.
WORLD, PALLETS, ROBOT, PEDESTAL = 1, 2, 4, 8
COL = {"world": (WORLD, PALLETS | ROBOT), "pallet": (PALLETS, WORLD | PALLETS | ROBOT | PEDESTAL),
       "robot": (ROBOT, WORLD | PALLETS), "pedestal": (PEDESTAL, PALLETS)}
# workcell/src/cell/workcell.rs: the stands reach 0.35 m past the outer targets; floor friction 0.6.
STAND_MARGIN_M = 0.35
FLOOR_FRICTION = 0.6
# Arm servo bandwidth (our choice: pnp's arm is kinematic, i.e. infinitely stiff; 15 Hz is as
# stiff as explicit stiffness stays well inside stability at 240 Hz, omega * dt = 0.39).
ARM_SERVO_HZ = 15.0
# Link density for the arm's capsules (our estimate: about 150 kg of arm, the M-20iD/25 is 210 kg).
ARM_DENSITY = 1000.0


def f(*xs):
    return " ".join(f"{x:.10g}" for x in xs)


def col(kind):
    t, a = COL[kind]
    return f'contype="{t}" conaffinity="{a}"'


def pallet_parts(p, pitch, relief):
    """pnp's pallet compound (workcell/src/cell/pallet.rs `pallet_parts`) as boxes and a cylinder:
    (type, pos, size). The band walls lose their 8 mm lead-in chamfer (pnp: convex hulls); each
    stops `relief` short of the band's outer corners (pnp: `band_corner_relief_m` on the stacked
    pallets, square corners on the active one)."""
    h, bt, wt = p["band_height_m"], p["base_plate_thickness_m"], p["wall_thickness_m"]
    fx, fy = p["footprint_m"][0] / 2, p["footprint_m"][1] / 2
    bx, by = fx - wt - p["band_clearance_m"], fy - wt - p["band_clearance_m"]
    t = p["band_thickness_m"]
    parts = []
    for s in (-1, 1):  # band walls on x, then on y
        parts.append(("box", (s * (bx - t / 2), 0, h / 2), (t / 2, by - relief, h / 2)))
    for s in (-1, 1):
        parts.append(("box", (0, s * (by - t / 2), h / 2), (bx - relief, t / 2, h / 2)))
    parts.append(("box", (0, 0, h + bt / 2), (fx, fy, bt / 2)))  # base plate
    z0, z1 = h + bt, pitch + h  # walls from the plate to the wall top (PalletConfig::wall_top_m)
    zc, wh = (z0 + z1) / 2, (z1 - z0) / 2
    for s in (-1, 1):
        parts.append(("box", (s * (fx - wt / 2), 0, zc), (wt / 2, fy, wh)))
    for s in (-1, 1):
        parts.append(("box", (0, s * (fy - wt / 2), zc), (fx - wt, wt / 2, wh)))
    r = p["boss_diameter_m"] / 2
    parts.append(("cylinder", (0, 0, z0 + p["boss_height_m"] / 2), (r, p["boss_height_m"] / 2)))
    return parts


def _volume(kind, size):
    if kind == "box":
        return 8 * size[0] * size[1] * size[2]
    return math.pi * size[0] ** 2 * 2 * size[1]


def build_mjcf(cfg, robot, sleep=False, arm_gains=None):
    """The cell as MJCF. `arm_gains`: [(kp, kv)] per joint, from `arm_servo_gains`."""
    L, P, G, T = cfg["layout"], cfg["pallet"], cfg["gripper"], cfg["timing"]
    n, pitch = L["pallet_count"], L["nesting_pitch_m"]
    dt = 1.0 / T["physics_hz"]
    out = [f'<mujoco model="pnp_cell ({SCENARIO}, generated by scripts/bench_mujoco.py)">',
           '  <compiler angle="radian" autolimits="true" eulerseq="XYZ"/>',
           # implicitfast: the finger servo (2e5 N/m, 2e3 N s/m on a 1.5 kg finger) is unstable
           # under explicit damping at 240 Hz; MuJoCo's docs recommend implicitfast anyway.
           f'  <option timestep="{dt:.10g}" integrator="implicitfast" gravity="0 0 -9.81">',
           f'    <flag sleep="{"enable" if sleep else "disable"}"/>',
           '  </option>',
           '  <worldbody>',
           f'    <geom name="floor" type="plane" size="5 5 0.1" friction="{FLOOR_FRICTION}" {col("world")}/>']
    for name, top, tgt in (("pick", L["pick_stand_top_m"], pick_target), ("place", L["place_stand_top_m"], place_target)):
        a, b = tgt(L, 0), tgt(L, 3)
        c = [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2]
        half = (abs(b[0] - a[0]) / 2 + STAND_MARGIN_M, abs(b[1] - a[1]) / 2 + STAND_MARGIN_M, top / 2)
        out.append(f'    <geom name="stand_{name}" type="box" pos="{f(c[0], c[1], top / 2)}" size="{f(*half)}" friction="{FLOOR_FRICTION}" {col("world")}/>')
    base = robot["base"]
    ph, pr = base["pedestal_height_m"], base["pedestal_radius_m"]
    out.append(f'    <geom name="pedestal" type="cylinder" pos="0 0 {ph / 2:.6g}" size="{f(pr, ph / 2)}" {col("pedestal")}/>')
    out.append(f'    <body name="base" pos="{f(*base["origin_xyz_m"])}">')
    for c in base.get("capsules", []):
        out.append(f'      <geom name="{c["name"]}" type="capsule" fromto="{f(*c["a_m"], *c["b_m"])}" size="{c["radius_m"]:.6g}" {col("pedestal")}/>')
    indent = "      "
    caps = robot["capsules"]
    for k, j in enumerate(robot["joints"]):
        rpy = j["origin_rpy_rad"]
        out.append(f'{indent}<body name="link{k + 1}" pos="{f(*j["origin_xyz_m"])}" euler="{f(*rpy)}" gravcomp="1">')
        indent += "  "
        out.append(f'{indent}<joint name="{j["name"]}" axis="{f(*j["axis"])}" range="{f(j["lower_rad"], j["upper_rad"])}"/>')
        for c in caps:
            if c["rides_on"] == j["name"]:
                out.append(f'{indent}<geom name="{c["name"]}" type="capsule" fromto="{f(*c["a_m"], *c["b_m"])}" size="{c["radius_m"]:.6g}" density="{ARM_DENSITY:g}" {col("robot")}/>')
    # The flange (robot.flange is the identity for the M-20iD/25), the palm and the fingers, as
    # workcell/src/cell/workcell.rs builds them: the flange's z points out of the tool.
    fl = robot["flange"]
    out.append(f'{indent}<body name="flange" pos="{f(*fl["origin_xyz_m"])}" euler="{f(*fl["origin_rpy_rad"])}" gravcomp="1">')
    indent += "  "
    out.append(f'{indent}<site name="flange" size="0.01"/>')
    palm_len = G["pad_top_below_flange_m"] - 0.02  # workcell.rs: the palm ends 2 cm above the pads
    palm_r = G["open_radius_m"] + G["pad_thickness_m"] + 0.006  # workcell.rs: 6 mm past the open pads
    out.append(f'{indent}<geom name="palm" type="cylinder" pos="0 0 {palm_len / 2:.6g}" size="{f(palm_r, palm_len / 2)}" density="{ARM_DENSITY:g}" {col("robot")}/>')
    pad_z = (G["pad_top_below_flange_m"] + G["pad_bottom_below_flange_m"]) / 2
    pad_half_h = (G["pad_bottom_below_flange_m"] - G["pad_top_below_flange_m"]) / 2
    for i in range(3):
        a = i * 2 * math.pi / 3
        u = (math.cos(a), math.sin(a))
        rr = G["open_radius_m"] + G["pad_thickness_m"] / 2
        out.append(f'{indent}<body name="finger{i}" pos="{f(u[0] * rr, u[1] * rr, pad_z)}" euler="0 0 {a:.6g}" gravcomp="1">')
        # Positive stroke closes: the slide points inward (-x of the finger frame).
        out.append(f'{indent}  <joint name="finger{i}" type="slide" axis="-1 0 0" range="0 {G["stroke_m"]:.6g}"/>')
        out.append(f'{indent}  <geom name="pad{i}" type="box" size="{f(G["pad_thickness_m"] / 2, G["pad_width_m"] / 2, pad_half_h)}" mass="{G["finger_mass_kg"]:.6g}" friction="{G["friction"]:.6g}" {col("robot")}/>')
        out.append(f'{indent}</body>')
    for _ in range(len(robot["joints"]) + 1):
        indent = indent[:-2]
        out.append(f"{indent}</body>")
    out.append("    </body>")

    # Pallets: free bodies, each the compound of 10 parts; pallet 0 is the episode's active one
    # (a reset puts it in the drawn slot) and carries the worn scenario's nesting spheres, whose
    # positions and sizes a reset draws. The spheres are massless, as in pnp.
    stacked, active = pallet_parts(P, pitch, P["band_corner_relief_m"]), pallet_parts(P, pitch, 0.0)
    nsph = int(cfg["wear"]["sphere_count"])
    # Where they stand in the file: every pallet on the pick stack, pallet0 in the slot visited
    # first (a reset writes each episode's poses).
    first = L["layer_order"][0] + 4 * (n // 4 - 1)
    slots = [first] + [i for i in range(n) if i != first]
    for i in range(n):
        out.append(f'    <body name="pallet{i}" pos="{f(*pick_seat(L, slots[i]))}">')
        out.append("      <freejoint/>")
        parts = active if i == 0 else stacked
        vol = sum(_volume(k, s) for k, _, s in parts)
        for k, (kind, pos, size) in enumerate(parts):
            m = P["mass_kg"] * _volume(kind, size) / vol
            out.append(f'      <geom name="pallet{i}_{k}" type="{kind}" pos="{f(*pos)}" size="{f(*size)}" mass="{m:.6g}" friction="{P["friction"]:.6g}" {col("pallet")}/>')
        if i == 0:
            for s in range(nsph):
                out.append(f'      <geom name="sphere{s}" type="sphere" pos="0 0 0.012" size="0.004" mass="0" {col("pallet")}/>')
        out.append("    </body>")
    out.append("  </worldbody>")

    # Actuators. Arm joints: a position servo whose setpoint MuJoCo integrates from the commanded
    # joint velocity (so a target set once per env step is reached by a linear ramp over its 10
    # physics steps, as pnp's setpoint moves every physics step), plus velocity feedforward on
    # the same command. Fingers: the centric gripper's common stroke ramps at the finger speed
    # and each finger's servo is pnp's (stiffness, damping, force limit).
    wr = robot["working_range"]
    gains = arm_gains or [(1.0, 0.0)] * len(robot["joints"])
    out.append("  <actuator>")
    for k, j in enumerate(robot["joints"]):
        kp, _ = gains[k]
        out.append(f'    <intvelocity name="{j["name"]}_pos" joint="{j["name"]}" kp="{kp:.6g}" actrange="{f(wr["lower_rad"][k], wr["upper_rad"][k])}"/>')
    for k, j in enumerate(robot["joints"]):
        _, kv = gains[k]
        out.append(f'    <velocity name="{j["name"]}_vel" joint="{j["name"]}" kv="{kv:.6g}"/>')
    fs = cfg["finger_servo"]
    for i in range(3):
        out.append(f'    <intvelocity name="finger{i}" joint="finger{i}" kp="{fs["stiffness_n_m"]:.6g}" kv="{fs["damping_n_s_m"]:.6g}" actrange="0 {G["stroke_m"]:.6g}" forcerange="{f(-G["grip_force_n"], G["grip_force_n"])}"/>')
    out.append("  </actuator>")
    out.append("</mujoco>")
    return "\n".join(out) + "\n"


def arm_servo_gains(mujoco, cfg, robot, q_home):
    """kp, kv per arm joint: critically damped at ARM_SERVO_HZ for the joint's own inertia at
    home (the diagonal of the mass matrix, the fingers and palm included)."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(cfg, robot))
    d = mujoco.MjData(m)
    d.qpos[:6] = q_home
    mujoco.mj_forward(m, d)
    import numpy as np
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)  # MuJoCo 4's signature (3.x took d.qM)
    w = 2 * math.pi * ARM_SERVO_HZ
    return [(full[k, k] * w * w, 2 * full[k, k] * w) for k in range(6)]


# ---- tool-down inverse kinematics (closed form) -------------------------------------------

class ToolDownIk:
    """Joint angles for a tool-down flange at (x, y, z) turned by phi, with J4 = 0: J2, J3 and
    J5 then rotate about parallel axes and J2 + J3 + J5 = pi/2 keeps the tool down, phi = J1 -
    J6 (workcell/src/robot/kinematics.rs `tool_down_pose`). The elbow-up branch that pnp's working
    range keeps; out-of-reach targets are projected onto the reach, and every joint is clamped
    to the working range, as pnp's drive clamps."""

    def __init__(self, robot):
        b, J = robot["base"], robot["joints"]
        self.z1 = b["origin_xyz_m"][2] + J[0]["origin_xyz_m"][2]  # J1 frame origin height
        self.p2 = (J[1]["origin_xyz_m"][0], J[1]["origin_xyz_m"][2])
        self.d = sum(j["origin_xyz_m"][1] for j in J[1:])  # lateral offset of the flange
        a = (J[2]["origin_xyz_m"][0], J[2]["origin_xyz_m"][2])
        bb = (J[3]["origin_xyz_m"][0] + J[4]["origin_xyz_m"][0], J[3]["origin_xyz_m"][2] + J[4]["origin_xyz_m"][2])
        self.wrist = J[5]["origin_xyz_m"][0]  # J5 to the flange, straight down when tool down
        self.l1, self.ba = math.hypot(*a), math.atan2(a[1], a[0])
        self.l2, self.bb = math.hypot(*bb), math.atan2(bb[1], bb[0])
        wr = robot["working_range"]
        self.lo, self.hi = wr["lower_rad"], wr["upper_rad"]

    def solve(self, x, y, z, phi):
        d = self.d
        rho2 = max(x * x + y * y, d * d + 1e-6)
        r = math.sqrt(rho2 - d * d)
        q1 = math.atan2(y, x) - math.atan2(d, r)
        # Wrist point in the J1 frame's (x, z) plane, relative to J2.
        dx, dz = r - self.p2[0], z + self.wrist - self.z1 - self.p2[1]
        dist = math.hypot(dx, dz)
        l1, l2 = self.l1, self.l2
        dist = min(max(dist, abs(l1 - l2) + 1e-6), l1 + l2 - 1e-6)
        c = (dist * dist - l1 * l1 - l2 * l2) / (2 * l1 * l2)
        delta = math.acos(max(-1.0, min(1.0, c)))
        # Ry(q) turns a vector by -q in the (x, z) plane: link 1 points at ba - q2, link 2 at
        # bb - q2 - q3, and link 2 is delta clockwise of link 1 (elbow up).
        theta1 = math.atan2(dz, dx) + math.atan2(l2 * math.sin(delta), l1 + l2 * math.cos(delta))
        q2 = self.ba - theta1
        q3 = delta - self.ba + self.bb
        q5 = math.pi / 2 - q2 - q3
        q = [q1, q2, q3, 0.0, q5, q1 - phi]
        return [min(max(v, lo), hi) for v, lo, hi in zip(q, self.lo, self.hi)]


# ---- pnp's Cartesian controller (workcell/src/robot/controller.rs), once per env step --------

def stoppable_speed(distance, accel, dt):
    if distance <= 0.0:
        return 0.0
    unit = accel * dt
    dd = distance / (unit * dt)
    n = max(1.0, math.ceil((-1.0 + math.sqrt(1.0 + 8.0 * dd)) * 0.5))
    while n > 1.0 and (n - 1.0) * n * 0.5 >= dd:
        n -= 1.0
    while n * (n + 1.0) * 0.5 < dd:
        n += 1.0
    return (dd + n * (n - 1.0) * 0.5) / n * unit


class Controller:
    def __init__(self, lim, p, phi):
        self.vmax, self.amax = lim["max_speed_m_s"], lim["max_accel_m_s2"]
        self.wmax, self.wamax = lim["max_phi_rate_rad_s"], lim["max_phi_accel_rad_s2"]
        self.p, self.v, self.phi, self.w = list(p), [0.0, 0.0, 0.0], phi, 0.0

    def step(self, target, tphi, dt):
        to = [t - p for t, p in zip(target, self.p)]
        dist = math.sqrt(sum(x * x for x in to))
        arrive = False
        if dist > 0.0:
            speed = min(self.vmax, stoppable_speed(dist, self.amax, dt))
            arrive = speed * dt >= dist * (1 - 1e-12)
            vdes = [x * speed / dist for x in to]
        else:
            vdes = [0.0, 0.0, 0.0]
        dv = [a - b for a, b in zip(vdes, self.v)]
        dvn = math.sqrt(sum(x * x for x in dv))
        if dvn > self.amax * dt:
            dv = [x * self.amax * dt / dvn for x in dv]
            arrive = False
        self.v = [a + b for a, b in zip(self.v, dv)]
        self.p = list(target) if arrive else [p + v * dt for p, v in zip(self.p, self.v)]
        dphi = tphi - self.phi
        rate = min(self.wmax, stoppable_speed(abs(dphi), self.wamax, dt))
        rdes = math.copysign(rate, dphi) if dphi != 0 else 0.0
        dw = rdes - self.w
        parr = rate * dt >= abs(dphi) * (1 - 1e-12) and dphi != 0
        if abs(dw) > self.wamax * dt:
            dw = math.copysign(self.wamax * dt, dw)
            parr = False
        self.w += dw
        self.phi = tphi if parr else self.phi + self.w * dt
        return self.p, self.phi

    def hold_at(self, p, v):
        s = math.sqrt(sum(x * x for x in v))
        self.p = list(p)
        self.v = [x * self.vmax / s for x in v] if s > self.vmax else list(v)


# ---- pnp's random numbers, bit for bit --------------------------------------------------
# pnp draws its walk and its episodes from rand_chacha's ChaCha8Rng seeded with rand_core's
# `seed_from_u64`, through rand 0.9's samplers. The same streams here give the MuJoCo cell the
# very actions and episodes pnp's bench gets. They are drawn before the clock starts (a ChaCha
# block costs about 100 us in Python, nanoseconds in Rust).

M32 = 0xFFFFFFFF


def _rotl(v, c):
    return ((v << c) & M32) | (v >> (32 - c))


class RustRng:
    """ChaCha8Rng::seed_from_u64 (64-bit block counter, stream 0) and the rand 0.9 samplers
    pnp uses: `random_range` on f32, f64 and u32 ranges, `random_bool`."""

    def __init__(self, seed=None, key=None, double_rounds=4):
        if key is None:  # rand_core::SeedableRng::seed_from_u64: PCG32 fills the 32-byte key
            words, state = [], seed & 0xFFFFFFFFFFFFFFFF
            for _ in range(8):
                state = (state * 6364136223846793005 + 11634580027462260723) & 0xFFFFFFFFFFFFFFFF
                xs = (((state >> 18) ^ state) >> 27) & M32
                rot = state >> 59
                words.append(((xs >> rot) | (xs << ((32 - rot) & 31))) & M32)
            self.key = words
        else:
            self.key = [int.from_bytes(key[i:i + 4], "little") for i in range(0, 32, 4)]
        self.dr, self.counter, self.buf, self.idx = double_rounds, 0, [], 0

    def _block(self):
        s = [0x61707865, 0x3320646E, 0x79622D32, 0x6B206574] + self.key + [self.counter & M32, self.counter >> 32, 0, 0]
        x = list(s)

        def qr(a, b, c, d):
            x[a] = (x[a] + x[b]) & M32; x[d] = _rotl(x[d] ^ x[a], 16)
            x[c] = (x[c] + x[d]) & M32; x[b] = _rotl(x[b] ^ x[c], 12)
            x[a] = (x[a] + x[b]) & M32; x[d] = _rotl(x[d] ^ x[a], 8)
            x[c] = (x[c] + x[d]) & M32; x[b] = _rotl(x[b] ^ x[c], 7)
        for _ in range(self.dr):
            qr(0, 4, 8, 12); qr(1, 5, 9, 13); qr(2, 6, 10, 14); qr(3, 7, 11, 15)
            qr(0, 5, 10, 15); qr(1, 6, 11, 12); qr(2, 7, 8, 13); qr(3, 4, 9, 14)
        self.counter += 1
        return [(a + b) & M32 for a, b in zip(x, s)]

    def u32(self):
        if self.idx >= len(self.buf):
            self.buf, self.idx = self._block(), 0
        self.idx += 1
        return self.buf[self.idx - 1]

    def u64(self):
        lo = self.u32()
        return (self.u32() << 32) | lo

    def f64_range(self, low, high):
        """rand 0.9 UniformFloat<f64>::sample_single(_inclusive): [1, 2) from 52 bits."""
        v = struct.unpack("<d", struct.pack("<Q", (self.u64() >> 12) | 0x3FF0000000000000))[0]
        return (v - 1.0) * (high - low) + low

    def f32_range(self, low, high):
        """The same in f32 (23 bits), with f32 arithmetic."""
        f32 = lambda v: struct.unpack("<f", struct.pack("<f", v))[0]
        v = struct.unpack("<f", struct.pack("<I", (self.u32() >> 9) | 0x3F800000))[0]
        low, high = f32(low), f32(high)
        return f32(f32(f32(v - 1.0) * f32(high - low)) + low)

    def u32_range(self, low, high):
        """rand 0.9 UniformInt<u32>::sample_single: [low, high), widening multiply."""
        rng_ = (high - 1 - low + 1) & M32
        m = self.u32() * rng_
        result, lo = m >> 32, m & M32
        if lo > ((-rng_) & M32):
            new_hi = (self.u32() * rng_) >> 32
            result += (lo + new_hi) > M32
        return low + result

    def bool_(self, p):
        return self.u64() < int(p * 2.0 ** 64)


def _f32(v):
    return struct.unpack("<f", struct.pack("<f", v))[0]


def wander_actions(seed, n):
    """workcell/src/bench.rs `Wander`: the 4 target coordinates move by U(-0.1, 0.1) per step
    (f32, clamped to [-1, 1]), the grip command flips with probability 0.02."""
    rng, a, out = RustRng(seed), [0.0] * 5, []
    for _ in range(n):
        for i in range(4):
            a[i] = min(1.0, max(-1.0, _f32(a[i] + rng.f32_range(-0.1, 0.1))))
        if rng.bool_(0.02):
            a[4] = -max(math.copysign(1.0, a[4]), 0.0) * 2.0 + 1.0
        out.append(list(a))
    return out


def episode_draws(cfg, seed):
    """What `PnpEnv::reset(seed)` draws, in its order: the active pallet, each pick column's
    pose noise (x, y, yaw), each pallet's friction, the active pallet's nesting spheres
    (`pallet::sample_nest_spheres`)."""
    L, P, W = cfg["layout"], cfg["pallet"], cfg["wear"]
    rng, n = RustRng(seed), L["pallet_count"]
    active = rng.u32_range(0, n)
    sym = lambda a: rng.f64_range(-a, a) if a > 0 else 0.0
    cols = [[sym(W["pose_noise_xy_m"]), sym(W["pose_noise_xy_m"]), sym(W["pose_noise_yaw_rad"])] for _ in range(4)]
    lo, hi = W["friction_range"]
    fr = [rng.f64_range(lo, hi) if hi > lo else lo for _ in range(n)]
    fx, fy = P["footprint_m"][0] / 2, P["footprint_m"][1] / 2
    bx, by = fx - P["wall_thickness_m"] - P["band_clearance_m"], fy - P["wall_thickness_m"] - P["band_clearance_m"]
    h, mg = P["band_height_m"], W["sphere_edge_margin_m"]
    th = min(max(P["band_taper_height_m"], 1e-4), h)
    uni = lambda a, b: rng.f64_range(a, b) if b > a else a
    spheres = []
    for _ in range(int(W["sphere_count"])):
        wall = rng.u32_range(0, 4)
        radius = uni(*W["sphere_radius_m"])
        prot = uni(*W["sphere_protrusion_m"])
        z = uni(mg, h - mg) if h > 2 * mg else h / 2
        inset = P["band_taper_m"] * max(1.0 - z / th, 0.0)  # pallet.rs band_inset_m
        half_len = (by if wall < 2 else bx) - inset
        s_ = uni(-max(half_len - mg, 0.0), max(half_len - mg, 0.0))
        # pnp's face is set in by the chamfer at this height; the boxes here have none, so the
        # sphere sits `inset` further out and protrudes from the straight face as pnp's does.
        dd = (bx if wall < 2 else by) + prot - radius
        sign = 1 if wall % 2 == 0 else -1
        spheres.append(([sign * dd, s_, z] if wall < 2 else [s_, sign * dd, z], radius))
    return {"active": active, "columns": cols, "frictions": fr, "spheres": spheres}


def bench_schedule(cfg, steps):
    """bench.rs's schedule: PnpEnv::new resets with seed 0 and the walk is Wander::new(7); each
    episode ends after `horizon_steps` (fixed horizon) at step i, and the next is reset with
    seed 1000 + i and walks Wander::new(1000 + i). Returns the first episode's draws, the
    actions of every step and, for each step that ends an episode, the next episode's draws."""
    H = cfg["timing"]["horizon_steps"]
    first = episode_draws(cfg, 0)
    actions, resets, seed = [], {}, 7
    while len(actions) < steps:
        actions += wander_actions(seed, min(H, steps - len(actions)))
        i = len(actions) - 1
        if len(actions) % H == 0:
            resets[i] = episode_draws(cfg, 1000 + i)
            seed = 1000 + i
    return first, actions, resets


# ---- the MuJoCo cell ----------------------------------------------------------------------

class MujocoCell:
    def __init__(self, mujoco, np, cfg, robot, sleep):
        self.mj, self.np, self.cfg = mujoco, np, cfg
        self.ik = ToolDownIk(robot)
        L = cfg["layout"]
        q_home = self.ik.solve(*L["home_m"], 0.0)
        gains = arm_servo_gains(mujoco, cfg, robot, q_home)
        self.xml = build_mjcf(cfg, robot, sleep=sleep, arm_gains=gains)
        m = self.m = mujoco.MjModel.from_xml_string(self.xml)
        self.d = mujoco.MjData(m)
        self.sleep = sleep
        self.n = L["pallet_count"]
        self.nphys = cfg["timing"]["physics_steps_per_env_step"]
        self.env_dt = self.nphys / cfg["timing"]["physics_hz"]
        self.horizon = cfg["timing"]["horizon_steps"]
        mo = cfg["motion"]
        self.ws_lo, self.ws_hi = mo["workspace_min"], mo["workspace_max"]
        self.lim = dict(cfg["controller"], max_speed_m_s=mo["max_speed_m_s"], max_accel_m_s2=mo["max_accel_m_s2"], max_phi_rate_rad_s=mo["max_phi_rate_rad_s"])
        self.max_lag = cfg["drive"]["max_lag_m"]
        self.flange = m.site("flange").id
        self.pallet_body = [m.body(f"pallet{i}").id for i in range(self.n)]
        self.pallet_qadr = [m.jnt_qposadr[m.body_jntadr[b]] for b in self.pallet_body]
        self.pallet_vadr = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in self.pallet_body])
        self.pallet_geoms = [[g for g in range(m.ngeom) if m.geom_bodyid[g] == b and not m.geom(g).name.startswith("sphere")] for b in self.pallet_body]
        self.spheres = [m.geom(f"sphere{s}").id for s in range(int(cfg["wear"]["sphere_count"]))]
        robot_bodies = {m.body(n).id for n in [f"link{k}" for k in range(1, 7)] + ["flange", "finger0", "finger1", "finger2"]}
        self.is_robot = np.array([m.geom_bodyid[g] in robot_bodies for g in range(m.ngeom)])
        self.is_pallet = np.array([m.geom_bodyid[g] in set(self.pallet_body) for g in range(m.ngeom)])
        self.finger_speed = cfg["gripper"]["finger_speed_m_s"]
        self.stroke = cfg["gripper"]["stroke_m"]
        self.awake_state = int(mujoco.mjtSleepState.mjS_AWAKE)
        self.pallet_body_arr = np.array(self.pallet_body)
        vel = self.pallet_vadr[:, None] + np.arange(6)[None, :]
        self.lin_idx, self.ang_idx = vel[:, :3], vel[:, 3:]

    # -- reset, as PnpEnv::reset + Workcell::reset draw it -----------------------------------
    def reset(self, draws):
        """Rebuilds the episode from `episode_draws` (pnp rebuilds its world; here the state is
        reset and the drawn poses, frictions and spheres written into the model and data)."""
        m, d, L = self.m, self.d, self.cfg["layout"]
        active, cols, fr = draws["active"], draws["columns"], draws["frictions"]
        self.mj.mj_resetData(m, d)
        placed = pallets_already_placed(L, active)
        # Body 0 is the active pallet (the one with the spheres); the others fill the other slots.
        slots = [active] + [i for i in range(self.n) if i != active]
        for body, slot in enumerate(slots):
            if slot in placed:
                pos, yaw = place_seat(L, slot), 0.0
            else:
                _, c, r = slot_indices(slot)
                dx, dy, yaw = cols[c + 2 * r]
                s = pick_seat(L, slot)
                pos = [s[0] + dx, s[1] + dy, s[2]]
            a = self.pallet_qadr[body]
            d.qpos[a:a + 3] = pos
            d.qpos[a + 3:a + 7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
            m.geom_friction[self.pallet_geoms[body], 0] = fr[slot]
        m.geom_friction[self.spheres, 0] = fr[active]
        for g, (centre, radius) in zip(self.spheres, draws["spheres"]):
            m.geom_pos[g] = centre
            m.geom_size[g, 0] = radius
            m.geom_rbound[g] = radius
            m.geom_aabb[g] = [0, 0, 0, radius, radius, radius]
        q0 = self.ik.solve(*L["home_m"], 0.0)
        d.qpos[:6] = q0
        d.act[:6] = q0  # the servos' setpoints
        self.mj.mj_forward(m, d)
        self.ctl = Controller(self.lim, d.site_xpos[self.flange].copy(), 0.0)
        self.q_cmd = list(q0)
        self.prev_flange = d.site_xpos[self.flange].copy()
        self.close = False
        self.steps = 0

    # -- one env step ------------------------------------------------------------------------
    def step(self, a):
        d, lo, hi = self.d, self.ws_lo, self.ws_hi
        t = [lo[i] + (min(1.0, max(-1.0, a[i])) + 1.0) / 2.0 * (hi[i] - lo[i]) for i in range(4)]
        p, phi = self.ctl.step(t[:3], t[3], self.env_dt)
        q = self.ik.solve(p[0], p[1], p[2], phi)
        v = [(qn - qo) / self.env_dt for qn, qo in zip(q, self.q_cmd)]
        self.q_cmd = q
        ctrl = d.ctrl
        ctrl[0:6] = v
        ctrl[6:12] = v
        self.close = a[4] > 0.0
        ctrl[12:15] = self.finger_speed if self.close else -self.finger_speed
        self.mj.mj_step(self.m, d, nstep=self.nphys)
        # pnp's drive: a setpoint that the arm cannot follow is pulled back to max_lag from it.
        fl = d.site_xpos[self.flange]
        lag = [p[i] - fl[i] for i in range(3)]
        lag_m = math.sqrt(sum(x * x for x in lag))
        if lag_m > self.max_lag:
            held = [fl[i] + lag[i] * self.max_lag / lag_m for i in range(3)]
            vel = [(fl[i] - self.prev_flange[i]) / self.env_dt for i in range(3)]
            self.ctl.hold_at(held, vel)
        self.prev_flange = fl.copy()
        self.steps += 1
        return self.steps >= self.horizon

    # -- what the step did -------------------------------------------------------------------
    def moving_pallets(self):
        """Pallets moving faster than 1 cm/s or 0.1 rad/s."""
        qv = self.d.qvel
        lin = (qv[self.lin_idx] ** 2).sum(axis=1) > 1e-4
        ang = (qv[self.ang_idx] ** 2).sum(axis=1) > 1e-2
        return int((lin | ang).sum())

    def awake_pallets(self):
        """Pallets MuJoCo simulates: awake with sleeping on, all of them with it off."""
        if not self.sleep:
            return self.n
        return int((self.d.body_awake[self.pallet_body_arr] == self.awake_state).sum())

    def arm_pallet_contact(self):
        n = self.d.ncon
        if n == 0:
            return False
        g = self.d.contact.geom[:n]
        r, p = self.is_robot, self.is_pallet
        return bool(((r[g[:, 0]] & p[g[:, 1]]) | (p[g[:, 0]] & r[g[:, 1]])).any())

    def fingers_open(self):
        return not self.close and float(self.d.act[6:9].max()) <= 0.0  # acts: 6 arm, 3 fingers


def bench_mujoco(mujoco, np, cfg, robot, steps, sleep, schedule=None):
    """bench.rs's random walk and idle floor on the MuJoCo cell. The walk's step state is
    pnp's split: `contact` when a pallet is awake (sleeping on) or moving (sleeping off),
    `gripper` when the fingers are closed or moving, `free` otherwise."""
    cell = MujocoCell(mujoco, np, cfg, robot, sleep)
    first, actions, resets_at = schedule or bench_schedule(cfg, steps)
    idle_draws = episode_draws(cfg, 7)
    state_n, state_s = [0, 0, 0], [0.0, 0.0, 0.0]
    ncon_sum = contact_steps = moving_sum = awake_sum = resets = niter_sum = 0
    reset_s = 0.0
    cell.reset(first)
    t0 = time.perf_counter()
    for i in range(steps):
        if sleep:
            busy = cell.awake_pallets() > 0
        else:
            busy = cell.moving_pallets() > 0
        state = 2 if busy else (0 if cell.fingers_open() else 1)
        ts = time.perf_counter()
        done = cell.step(actions[i])
        state_s[state] += time.perf_counter() - ts
        state_n[state] += 1
        ncon_sum += cell.d.ncon
        niter_sum += int(cell.d.solver_niter[0])
        contact_steps += cell.arm_pallet_contact()
        moving_sum += cell.moving_pallets()
        awake_sum += cell.awake_pallets()
        if done:
            r0 = time.perf_counter()
            cell.reset(resets_at[i])
            reset_s += time.perf_counter() - r0
            resets += 1
    wall = time.perf_counter() - t0
    stepping = sum(state_s)

    # The idle floor: the arm holding still at home, the gripper open (bench.rs: reset with
    # seed 7, 24 steps to settle, then steps/4 clamped to 100..600).
    cell.reset(idle_draws)
    L, lo, hi = cfg["layout"], cell.ws_lo, cell.ws_hi
    hold = [2 * (v - lo[i]) / (hi[i] - lo[i]) - 1 for i, v in enumerate(L["home_m"])] + [2 * (0 - lo[3]) / (hi[3] - lo[3]) - 1, -1.0]
    for _ in range(24):
        cell.step(hold)
    idle_steps = min(600, max(100, steps // 4))
    ti = time.perf_counter()
    for _ in range(idle_steps):
        cell.step(hold)
    idle_rate = idle_steps / (time.perf_counter() - ti)
    return {
        "sleep": sleep,
        "env_steps": steps,
        "env_steps_per_sec": steps / wall,
        "physics_steps_per_sec": steps * cell.nphys / wall,
        "us_per_env_step": wall * 1e6 / steps,
        # Without the statistics gathered between steps and the resets: the cell's own cost.
        "step_only_env_steps_per_sec": steps / stepping,
        "us_per_reset": reset_s * 1e6 / max(resets, 1),
        "mean_ncon": ncon_sum / steps,
        # Newton iterations of the env step's last physics step (MuJoCo's default cap is 100).
        "mean_solver_iterations": niter_sum / steps,
        "arm_pallet_contact_share": contact_steps / steps,
        "mean_moving_pallets": moving_sum / steps,
        "mean_awake_pallets": awake_sum / steps,
        "states": [{"state": s, "share_of_steps": state_n[k] / steps,
                    "us_per_env_step": state_s[k] * 1e6 / state_n[k] if state_n[k] else 0.0}
                   for k, s in enumerate(("free", "gripper", "contact"))],
        "idle_env_steps_per_sec": idle_rate,
        "idle_ncon": cell.d.ncon,
        "idle_awake_pallets": cell.awake_pallets(),
    }


def run_pnp(pnp, steps, core):
    cmd = ["taskset", "-c", str(core), pnp, "bench", "env", "--scenario", SCENARIO, "--steps", str(steps), "--k", "1", "--json"]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pnp", help="the pnp binary (target/release/pnp)")
    p.add_argument("--steps", type=int, default=12000)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--core", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--write-model", metavar="PATH", help="write the generated MJCF (sleeping off) and exit")
    a = p.parse_args()

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import mujoco
    import numpy as np

    cfg, robot = project_config()
    if a.write_model:
        ik = ToolDownIk(robot)
        gains = arm_servo_gains(mujoco, cfg, robot, ik.solve(*cfg["layout"]["home_m"], 0.0))
        head = ("<!-- Generated by `python scripts/bench_mujoco.py --write-model` from assets/robot/fanuc_m20id25.toml,\n"
                f"     workcell/src/config.rs and cell/layout.rs with assets/scenarios/{SCENARIO}.toml, workcell/src/robot/controller.rs and\n"
                "     workcell/src/cell/workcell.rs (MuJoCo " + mujoco.__version__ + "). Regenerate rather than edit. The bench\n"
                "     builds the same model in memory, once with sleeping off (as here) and once with it on.\n"
                "     pallet0 is each episode's active pallet: a reset moves it to the drawn slot and writes\n"
                "     its nesting spheres' positions and radii. -->\n")
        Path(a.write_model).parent.mkdir(parents=True, exist_ok=True)
        Path(a.write_model).write_text(head + build_mjcf(cfg, robot, sleep=False, arm_gains=gains))
        print(f"wrote {a.write_model} (MuJoCo {mujoco.__version__})")
        return
    if not a.pnp:
        p.error("--pnp is required")
    os.sched_setaffinity(0, {a.core})  # MuJoCo's step is single-threaded; pinned like pnp

    t = time.perf_counter()
    schedule = bench_schedule(cfg, a.steps)  # pnp's walk and episodes, drawn once
    print(f"drew pnp's walk and episodes in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    rounds = []
    for r in range(a.rounds):
        row = {"load_avg_start": os.getloadavg()}
        # Alternate which side goes first, so neither always runs on the warmer machine.
        order = ["pnp", "mujoco", "mujoco_sleep"] if r % 2 == 0 else ["mujoco_sleep", "mujoco", "pnp"]
        for side in order:
            if side == "pnp":
                row["pnp"] = run_pnp(a.pnp, a.steps, a.core)
            else:
                row[side] = bench_mujoco(mujoco, np, cfg, robot, a.steps, sleep=(side == "mujoco_sleep"), schedule=schedule)
        row["load_avg"] = os.getloadavg()
        row["pnp_vs_mujoco_ratio"] = row["pnp"]["env_steps_per_sec"] / row["mujoco"]["env_steps_per_sec"]
        row["pnp_vs_mujoco_sleep_ratio"] = row["pnp"]["env_steps_per_sec"] / row["mujoco_sleep"]["env_steps_per_sec"]
        rounds.append(row)
        print(f"round {r + 1}: pnp {row['pnp']['env_steps_per_sec']:.0f}, mujoco {row['mujoco']['env_steps_per_sec']:.0f}, "
              f"mujoco+sleep {row['mujoco_sleep']['env_steps_per_sec']:.0f} env steps/s, load {row['load_avg'][0]:.2f}", file=sys.stderr)

    med = lambda xs: statistics.median(xs)
    col_ = lambda side, key: [row[side][key] for row in rounds]
    out = {
        "scenario": SCENARIO,
        "steps": a.steps,
        "rounds": a.rounds,
        "mujoco_version": mujoco.__version__,
        "mujoco_solver": "Newton, iterations=100, tolerance=1e-8 (MuJoCo defaults); integrator implicitfast",
        "pnp_env_steps_per_s": col_("pnp", "env_steps_per_sec"),
        "mujoco_env_steps_per_s": col_("mujoco", "env_steps_per_sec"),
        "mujoco_sleep_env_steps_per_s": col_("mujoco_sleep", "env_steps_per_sec"),
        "pnp_vs_mujoco_ratio": [r["pnp_vs_mujoco_ratio"] for r in rounds],
        "pnp_vs_mujoco_sleep_ratio": [r["pnp_vs_mujoco_sleep_ratio"] for r in rounds],
        "pnp_idle_env_steps_per_s": col_("pnp", "idle_env_steps_per_sec"),
        "mujoco_idle_env_steps_per_s": col_("mujoco", "idle_env_steps_per_sec"),
        "mujoco_sleep_idle_env_steps_per_s": col_("mujoco_sleep", "idle_env_steps_per_sec"),
        "pnp_mean_awake_pallets": col_("pnp", "mean_awake_pallets"),
        "pnp_contact_state_share": [next(s["share_of_steps"] for s in r["pnp"]["states"] if s["state"] == "contact") for r in rounds],
        "pnp_contacts_per_step": None,  # `pnp bench env` does not report a contact count
        "mujoco_contacts_per_step": col_("mujoco", "mean_ncon"),
        "mujoco_sleep_contacts_per_step": col_("mujoco_sleep", "mean_ncon"),
        "mujoco_arm_pallet_contact_share": col_("mujoco", "arm_pallet_contact_share"),
        "mujoco_sleep_arm_pallet_contact_share": col_("mujoco_sleep", "arm_pallet_contact_share"),
        "mujoco_mean_moving_pallets": col_("mujoco", "mean_moving_pallets"),
        "mujoco_sleep_mean_moving_pallets": col_("mujoco_sleep", "mean_moving_pallets"),
        "mujoco_sleep_mean_awake_pallets": col_("mujoco_sleep", "mean_awake_pallets"),
        "mujoco_step_only_env_steps_per_s": col_("mujoco", "step_only_env_steps_per_sec"),
        "mujoco_sleep_step_only_env_steps_per_s": col_("mujoco_sleep", "step_only_env_steps_per_sec"),
        "pnp_state_shares": [{c["state"]: c["share_of_steps"] for c in r["pnp"]["states"]} for r in rounds],
        "mujoco_state_shares": [{c["state"]: c["share_of_steps"] for c in r["mujoco"]["states"]} for r in rounds],
        "mujoco_sleep_state_shares": [{c["state"]: c["share_of_steps"] for c in r["mujoco_sleep"]["states"]} for r in rounds],
        "mujoco_solver_iterations": col_("mujoco", "mean_solver_iterations"),
        "mujoco_sleep_solver_iterations": col_("mujoco_sleep", "mean_solver_iterations"),
        "load_avg_start": [r["load_avg_start"] for r in rounds],
        "load_avg": [r["load_avg"] for r in rounds],
        "rounds_detail": rounds,
    }
    for k in [k for k in out if isinstance(out[k], list) and out[k] and isinstance(out[k][0], (int, float))]:
        out[k + "_median"] = med(out[k])
    if a.json:
        print(json.dumps(out))
        return
    print(f"MuJoCo {mujoco.__version__} against pnp, scenario {SCENARIO}, {a.steps} env steps per side, {a.rounds} rounds, core {a.core}")
    hdr = ["round", "pnp", "mujoco", "ratio", "mj+sleep", "ratio", "pnp idle", "mj idle", "mj+sl idle", "pnp awake", "mj moving", "mj+sl awake", "mj arm-pallet", "mj ncon", "load"]
    print(" | ".join(hdr))
    for i, r in enumerate(rounds):
        print(" | ".join([str(i + 1), f"{r['pnp']['env_steps_per_sec']:.0f}", f"{r['mujoco']['env_steps_per_sec']:.0f}", f"{r['pnp_vs_mujoco_ratio']:.2f}",
                          f"{r['mujoco_sleep']['env_steps_per_sec']:.0f}", f"{r['pnp_vs_mujoco_sleep_ratio']:.2f}",
                          f"{r['pnp']['idle_env_steps_per_sec']:.0f}", f"{r['mujoco']['idle_env_steps_per_sec']:.0f}", f"{r['mujoco_sleep']['idle_env_steps_per_sec']:.0f}",
                          f"{r['pnp']['mean_awake_pallets']:.2f}", f"{r['mujoco']['mean_moving_pallets']:.2f}", f"{r['mujoco_sleep']['mean_awake_pallets']:.2f}",
                          f"{r['mujoco']['arm_pallet_contact_share']:.1%}", f"{r['mujoco']['mean_ncon']:.0f}", f"{r['load_avg'][0]:.2f}"]))
    print(f"median ratio: {out['pnp_vs_mujoco_ratio_median']:.2f} (MuJoCo defaults), {out['pnp_vs_mujoco_sleep_ratio_median']:.2f} (sleeping on); aim >= 5")


if __name__ == "__main__":
    main()
