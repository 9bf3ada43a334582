"""The PR2 needle-insertion scene: geometry constants and the MJCF model.

The model is generated from the PR2 right-arm kinematic facts shipped in
``assets/pr2_arm_kinematics.json`` (joint origins, axes, limits, damping,
link masses, centres of mass and inertias of the public PR2 description) by
:func:`build_mjcf`, and shipped as ``assets/pr2_insertion.xml``
(``python -m tpsn_jax.sim.model`` regenerates it; a test checks they agree).

Frame: the PR2's ``base_footprint`` (x forward, y left, z up, floor z = 0).
The arm's torso lift is 0.25 m (the Berkeley LfD tabletop setting), so the
shoulder pan axis sits at (-0.05, -0.188, 1.040675).  Table top z = 0.77.

Design choices (and why):

* **Grasp = weld equality** ``grasp`` between the palm and the needle, off at
  the start and switched on (``eq_active``) at the grasp step with the
  relative pose captured then (``eq_data``), if the needle lies between the
  fingers.  A two-finger friction grasp also works in MJX but let the needle
  slip along the approach axis during the 180-degree roll and costs ~30 more
  constraint rows.  Fingers are drawn (visual capsules) but do not collide.
* **Right pad = mocap body** built from four boxes around a square hole 2.5 mm
  wider than the needle on each side by default (``hole_clearance``); a test
  offset moves it by ``mocap_pos``,
  which is ``Data``, so every offset shares one compiled model.
* **Contacts**: only the needle collides (with both pads and the table); the
  arm does not, which keeps ~20 contacts and ~90 constraint rows.  Contact
  ``solref 0.01 1`` / ``solimp 0.95 0.99 0.001``: MuJoCo's default 0.02 s is
  soft enough for the stiff arm to push the needle through the rim of a
  2.5 mm-clearance hole.
* **Options**: dt 5 ms, ``implicitfast`` (stable with joint damping and stiff
  position servos), Newton solver with 4 iterations / 8 line-search steps
  (fewer iterations diverged or changed outcomes), pyramidal cones, dense
  Jacobians (nv = 13, MJX's sparse path pays off only for large nv).
* **Actuation**: position servos on the 7 joints (kp/kv per joint group below),
  gravity compensation on the arm bodies, controls sent with velocity
  feed-forward ``q* + (kv / kp) qd*`` so the servo does not lag a moving target.
"""

from __future__ import annotations

import json
import math
import os
from typing import Optional

from tpsn_jax._src.assets import asset_path

TORSO_LIFT = 0.25
SHOULDER_PAN = (-0.05, 0.0, 0.790675 + TORSO_LIFT)  # torso_lift_link origin; pan joint adds y
TABLE_TOP = 0.77

NEEDLE_HALF = (0.01, 0.01, 0.07)  # a 2 x 2 x 14 cm box
NEEDLE_MASS = 0.05
LEFT_PAD_CENTRE = (0.70, -0.05, TABLE_TOP + 0.01)
LEFT_PAD_HALF = (0.06, 0.06, 0.01)
NEEDLE_START = (LEFT_PAD_CENTRE[0], LEFT_PAD_CENTRE[1], TABLE_TOP + 0.02 + NEEDLE_HALF[2])
HOLE_CLEARANCE = 0.0025  # per side
HOLE_HALF = NEEDLE_HALF[0] + HOLE_CLEARANCE
PAD_HALF = 0.06  # right pad outer half width
PAD_THICK_HALF = 0.01
MAX_CLEARANCE = round(PAD_HALF - NEEDLE_HALF[0] - 0.005, 9)  # keeps 5 mm of pad around the hole
RIGHT_PAD_CENTRE = (0.70, -0.35, 0.86)  # hole centre in the demo scene; top face 0.87

JOINT_GAINS = {  # kp (N m / rad), kv (N m s / rad)
    "r_shoulder_pan_joint": (6000.0, 300.0),
    "r_shoulder_lift_joint": (6000.0, 300.0),
    "r_upper_arm_roll_joint": (2000.0, 100.0),
    "r_elbow_flex_joint": (2000.0, 100.0),
    "r_forearm_roll_joint": (1000.0, 50.0),
    "r_wrist_flex_joint": (1000.0, 50.0),
    "r_wrist_roll_joint": (1000.0, 50.0),
}
# the compliant variant's six site actuators, in the target frame: translations, then rotations
CARTESIAN_AXES = ("x", "y", "z", "rx", "ry", "rz")
_UNIT_6 = [[float(i == j) for j in range(6)] for i in range(6)]
# right-arm "untucked" posture (the left-arm posture of the tabletop scene, mirrored)
HOME_QPOS = (-0.4, 1.0, 0.0, -2.05, 0.0, -0.1, 0.0)


def kinematics_facts() -> dict:
    """The shipped PR2 right-arm facts (``assets/pr2_arm_kinematics.json``)."""
    return json.loads(asset_path("pr2_arm_kinematics.json").read_text())


def _vec(v):
    return " ".join(f"{float(a):.6g}" for a in v)


def _inertial(link):
    com = link.get("com", [0, 0, 0])
    inertia = link.get("inertia")
    mass = link["mass"]
    if inertia is None:  # palm: no inertia in the source; a solid box of its proxy size
        full = f'diaginertia="{_vec([mass * 0.003] * 3)}"'
    else:
        full = 'fullinertia="{}"'.format(_vec([inertia[k] for k in ("ixx", "iyy", "izz", "ixy",
                                                                    "ixz", "iyz")]))
    return f'<inertial pos="{_vec(com)}" mass="{mass:.6g}" {full}/>'


def _capsule(link, rgba="0.7 0.7 0.75 1"):
    cap = link.get("capsule")
    if not cap:
        return ""
    return (f'<geom type="capsule" fromto="{_vec(cap["from"])} {_vec(cap["to"])}" '
            f'size="{cap["radius"]:.4g}" rgba="{rgba}"/>')


def hole_half_width(hole_clearance: float = HOLE_CLEARANCE) -> float:
    """Half width of the right pad's square hole (m) for a clearance per side (m).

    Raises ``ValueError`` unless ``0 < hole_clearance`` and the pad keeps a
    wall at least 5 mm wide around the hole.
    """
    c = float(hole_clearance)
    if not (math.isfinite(c) and 0.0 < c <= MAX_CLEARANCE):
        raise ValueError(f"hole_clearance must be in (0, {MAX_CLEARANCE:g}] m, got "
                         f"{hole_clearance!r}")
    return round(NEEDLE_HALF[0] + c, 9)


def needle_start(needle_half=NEEDLE_HALF):
    """Centre ``(3,)`` of the upright needle standing on the left pad (m)."""
    return (LEFT_PAD_CENTRE[0], LEFT_PAD_CENTRE[1], TABLE_TOP + 0.02 + float(needle_half[2]))


def build_mjcf(facts: Optional[dict] = None, needle_half=NEEDLE_HALF,
               hole_clearance: float = HOLE_CLEARANCE, compliant: bool = False) -> str:
    """The scene's MJCF text, generated from the kinematic facts.

    ``needle_half`` gives the needle box's half sizes (m) and
    ``hole_clearance`` the right pad's hole clearance per side around the
    default needle's 2 cm square (m; the pad's outer size is kept); the
    shipped file is the default needle and clearance.  ``compliant`` adds the
    Cartesian impedance of :mod:`tpsn_jax.sim.compliance` (a mocap target
    frame and six site actuators, off until its rollout switches them on).
    """
    facts = kinematics_facts() if facts is None else facts
    hole_half = hole_half_width(hole_clearance)
    start = needle_start(needle_half)
    joints = {j["name"]: j for j in facts["arm_joints"]}
    fixed = {j["name"]: j for j in facts["fixed_joints"]}
    links = facts["links"]
    tool = fixed["r_gripper_tool_joint"]["origin_xyz"]

    def joint_xml(name):
        j = joints[name]
        rng = ""
        if j["limit_lower"] is not None:
            rng = f' range="{j["limit_lower"]:.6g} {j["limit_upper"]:.6g}"'
        return (f'<joint name="{name}" axis="{_vec(j["axis"])}" damping="{j["damping"]:.4g}"'
                f'{rng}/>')

    # the chain: each actuated joint's child link, merged with the fixed link that follows it
    chain = [
        ("r_shoulder_pan_joint", ["r_shoulder_pan_link"]),
        ("r_shoulder_lift_joint", ["r_shoulder_lift_link"]),
        ("r_upper_arm_roll_joint", ["r_upper_arm_roll_link", "r_upper_arm_link"]),
        ("r_elbow_flex_joint", ["r_elbow_flex_link"]),
        ("r_forearm_roll_joint", ["r_forearm_roll_link", "r_forearm_link"]),
        ("r_wrist_flex_joint", ["r_wrist_flex_link"]),
        ("r_wrist_roll_joint", ["r_wrist_roll_link", "r_gripper_palm_link"]),
    ]
    body_xml = []
    for name, link_names in chain:
        j = joints[name]
        # a roll joint's 0.1 kg connector link is merged into the fixed link after it
        main = link_names[-1]
        parts = [f'<body name="{main}" pos="{_vec(j["origin_xyz"])}" gravcomp="1">',
                 joint_xml(name), _inertial(links[main]), _capsule(links[main])]
        if main == "r_gripper_palm_link":
            parts.append(f'<site name="tool" pos="{_vec(tool)}" size="0.005"/>')
            for side, sign in (("l", 1), ("r", -1)):
                parts.append(f'<geom type="capsule" fromto="0.08 {0.012 * sign:.3f} 0 '
                             f'0.17 {0.012 * sign:.3f} 0" size="0.008" rgba="0.3 0.3 0.35 1"/>')
        body_xml.append(parts)
    arm = ""
    for parts in reversed(body_xml):
        inner = arm
        arm = "\n".join(parts) + ("\n" + inner if inner else "") + "\n</body>"

    actuators = "\n".join(
        f'<position name="{name}_servo" joint="{name}" kp="{kp:g}" kv="{kv:g}"/>'
        for name, (kp, kv) in JOINT_GAINS.items())
    hx, hy, hz = (float(h) for h in needle_half)
    strip = (PAD_HALF - hole_half) / 2
    off = hole_half + strip
    pad_geoms = [
        f'<geom name="pad_py" type="box" pos="0 {off:.5f} 0" size="{PAD_HALF} {strip:.5f} {PAD_THICK_HALF}"/>',
        f'<geom name="pad_my" type="box" pos="0 {-off:.5f} 0" size="{PAD_HALF} {strip:.5f} {PAD_THICK_HALF}"/>',
        f'<geom name="pad_px" type="box" pos="{off:.5f} 0 0" size="{strip:.5f} {hole_half:.5f} {PAD_THICK_HALF}"/>',
        f'<geom name="pad_mx" type="box" pos="{-off:.5f} 0 0" size="{strip:.5f} {hole_half:.5f} {PAD_THICK_HALF}"/>',
    ]
    pads = "\n".join("      " + g.replace("<geom ", '<geom class="collide" ') for g in pad_geoms)
    target, cartesian = "", ""
    if compliant:  # a tool-target frame (mocap) and a 6-D spring of the tool site to it, gains 0
        target = ('\n    <body name="tool_target" mocap="true" pos="0 0 0">\n'
                  '      <site name="tool_target" size="0.004"/>\n    </body>')
        cartesian = "".join(
            f'\n<general name="cartesian_{axis}" site="tool" refsite="tool_target" '
            f'gear="{_vec(gear)}" gaintype="fixed" gainprm="0" biastype="affine" biasprm="0 0 0"/>'
            for axis, gear in zip(CARTESIAN_AXES, _UNIT_6))
    return f"""<mujoco model="pr2_insertion">
  <!-- Generated by tpsn_jax.sim.model.build_mjcf from assets/pr2_arm_kinematics.json. -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="4"
          ls_iterations="8" cone="pyramidal" jacobian="dense"/>
  <default>
    <geom contype="0" conaffinity="0" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <joint armature="0.05"/>
    <default class="collide">
      <geom contype="1" conaffinity="1" friction="1 0.005 0.0001" rgba="0.8 0.5 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0.5 0 2.5" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.9 0.9 0.9 1"/>
    <geom name="table" class="collide" type="box" pos="1.0 0 {TABLE_TOP - 0.1:.4f}" size="0.85 0.85 0.1" rgba="0.6 0.45 0.3 1"/>
    <geom name="left_pad" class="collide" type="box" pos="{_vec(LEFT_PAD_CENTRE)}" size="{_vec(LEFT_PAD_HALF)}" rgba="0.2 0.5 0.8 1"/>
    <body name="torso_lift_link" pos="{_vec(SHOULDER_PAN)}">
{arm}
    </body>
    <body name="needle" pos="{_vec(start)}">
      <freejoint name="needle_free"/>
      <geom name="needle_geom" class="collide" type="box" size="{hx} {hy} {hz}" mass="{NEEDLE_MASS}" rgba="0.9 0.1 0.1 1"/>
    </body>
    <body name="right_pad" mocap="true" pos="{_vec(RIGHT_PAD_CENTRE)}">
{pads}
    </body>{target}
  </worldbody>
  <equality>
    <weld name="grasp" body1="r_gripper_palm_link" body2="needle" active="false" solref="0.01 1"/>
  </equality>
  <actuator>
{actuators}{cartesian}
  </actuator>
  <keyframe>
    <key name="home" qpos="{_vec(HOME_QPOS)} {_vec(start)} 1 0 0 0"/>
  </keyframe>
</mujoco>
"""


def model_path():
    """Path of the shipped ``assets/pr2_insertion.xml``."""
    return asset_path("pr2_insertion.xml")


def load_model(needle_half=NEEDLE_HALF, hole_clearance: float = HOLE_CLEARANCE,
               compliant: bool = False):
    """The scene as a ``mujoco.MjModel``: the shipped file, or generated for another variant.

    Arguments as in :func:`build_mjcf`.
    """
    import mujoco

    default = (tuple(float(h) for h in needle_half) == tuple(NEEDLE_HALF)
               and float(hole_clearance) == HOLE_CLEARANCE and not compliant)
    if default:
        return mujoco.MjModel.from_xml_string(model_path().read_text())
    return mujoco.MjModel.from_xml_string(build_mjcf(needle_half=needle_half,
                                                     hole_clearance=hole_clearance,
                                                     compliant=compliant))


if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    out = os.path.join(here, "..", "..", "assets", "pr2_insertion.xml")
    with open(out, "w") as fh:
        fh.write(build_mjcf())
    print("wrote", os.path.normpath(out))
