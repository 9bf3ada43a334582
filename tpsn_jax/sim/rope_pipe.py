r"""Tightening a rope around a pipe with a rope longer than in the demonstrations (seed 001 §2.6).

The seed: "kinematic execution of a warped trajectory will often fail to
tighten the knot fully when the rope is longer than the one used in
demonstration"; with the longer rope "[our method] applied an outward force,
so the rope was taut and stayed [on] the pipe" while with the baseline "the
rope fell off the pipe"; "the side-to-side gains drop to zero during
tightening, when the behavior is dominated by the pulling force" (Fig. 2.5,
2.6).

**Scene** (:func:`build_mjcf`; the demo scene ships as ``assets/rope_pipe.xml``):
a fixed vertical pipe (radius 2.5 cm, from 10 to 45 cm above the table, its
lower end free: a rope that slides below it has fallen off); a 1 cm thick rope
(MuJoCo cable composite with the ``mujoco.elasticity.cable`` plugin, 1.5 cm
segments, 40 g/m, friction 0.5) wrapped around the back of the pipe at 30 cm,
its ends held by the two free grippers of :mod:`tpsn_jax.sim.deformable`
15 cm in front of the pipe.  The seed's knot is reduced to this wrap (the rope
does not collide with itself).  Rope beyond the tight wrap is slack and sags in
the two leads; every scene settles for 1.5 s with the grippers still (the state
the previous stage leaves) before the 6.5 s stage.

**The stage**: a lead-in (0.3-2.0 s) moves the grippers from 7 cm to 12 cm to
either side of the pipe and 2 cm down (:func:`lead_in`); then the tightening
pull.  **Demonstrations** (:data:`DEMO_SPECS`, natural variation): where along
the rope each hand holds it (1-5 segments from its end), how hard the teacher
pulls (8.5-11.5 N), when the pull starts (2.2-2.6 s) and a 1 cm jitter of the
pipe.  The teacher follows the lead-in, then holds ``x, z`` and pulls each end
straight out sideways (``-y`` / ``+y``) with its force (ramped over 0.5 s, 40
N s/m of damping) to the end of the stage: the rope ends taut at the teacher's
force, the grippers wherever that takes them.

**Test scenes** (:data:`EXPERIMENT_SCENES`): the rope 0, 3, 6, 9 and 12 cm longer
than the demonstrations' (held 3 segments from each end) x 5 pipe placements
(nominal and 2 cm forward, back, left, right): 25 scenes, 20 with a longer
rope, both controllers on each.  12 cm is the longest extra length whose loop
is still on the pipe after the settle in every placement (+14 cm already falls
off in one; :func:`settle` records this, and a scene that starts off the pipe
would be reported as invalid).

**Metrics, fixed before running** (:func:`rope_on_pipe`, :func:`end_tension`):

* *on the pipe* at the end: rope points within 1.5 cm of the pipe's surface,
  above its lower end, still wrap the back of the pipe (they fall in at least
  2 of the 6 30-degree bins of its back half; a rope that fell off touches none);
* *tension* at the end: the rope-gripper weld forces averaged over the last
  0.5 s, the smaller of the two hands (a rope is taut only if both leads are);
* *success*: on the pipe and end tension >= :data:`TAUT_TENSION` (2 N, about
  ten times the rope's weight; a slack rope hanging from the grippers pulls on
  each with well under 1 N).

The learned gains are read on the reference timeline: during the lead-in
(:data:`BEFORE_PULL`) and while *tightening* (:data:`TIGHTENING`, every demo
pulls at full force from 3.1 s); "near zero" is below 10 % of the prior
:data:`~tpsn_jax.sim.deformable.KP0`.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import deformable as dfm

DT = 0.002  # s physics step
STEPS_PER_WAYPOINT = int(round(dfm.CONTROL_DT / DT))
N_WAYPOINTS = 130  # 6.5 s stage
SETTLE_S = 1.5
PIPE_XY = (0.55, 0.0)
PIPE_RADIUS = 0.025
PIPE_Z = (0.10, 0.45)  # lower (free) end and top of the pipe, m above the table
WRAP_Z = 0.30
HAND_STARTS = ((0.40, -0.07, WRAP_Z + 0.02), (0.40, 0.07, WRAP_Z + 0.02))  # stage start
HAND_PULL = ((0.40, -0.12, WRAP_Z), (0.40, 0.12, WRAP_Z))  # where the pull starts
LEAD_IN = (0.3, 2.0)  # s: the grippers move from HAND_STARTS to HAND_PULL
ROPE_RADIUS = 0.005
SEGMENT = 0.015  # nominal cable segment length (m)
ROPE_DENSITY = 500.0  # kg/m^3: 40 g per metre at 1 cm thickness
ROPE_BEND = 3e5  # Pa: cable plugin bending and twisting moduli
ROPE_DAMPING = 0.003
FRICTION = 0.5
DEMO_SLACK = 0.06  # m of rope beyond the tight wrap (grippers at HAND_PULL) between nominal grasps
NOMINAL_TAIL = 3  # segments between each rope end and its grasp in the test scenes
TAUT_TENSION = 2.0  # N
ON_PIPE_MARGIN = 0.015  # m beyond the pipe and rope surfaces
ON_PIPE_BINS = 2  # of the 6 30-degree bins behind the pipe axis
TEACHER_DAMPING = 40.0  # N s/m along the pull
PULL_RAMP = 0.5  # s
BEFORE_PULL = (0.5, 1.5)  # s: the lead-in
TIGHTENING = (3.5, N_WAYPOINTS * dfm.CONTROL_DT)
END_WINDOW = 0.5  # s over which the end tension is averaged


# ---- geometry ----------------------------------------------------------------------------


def _wrap_path(pipe_xy, starts):
    """Tight path hand -> tangent -> arc around the back -> tangent -> hand (z = WRAP_Z)."""
    c = np.asarray(pipe_xy, float)
    rw = PIPE_RADIUS + ROPE_RADIUS + 0.002
    hl, hr = (np.asarray(s, float) for s in starts)

    def tangent_angle(h, sign):
        dxy = h[:2] - c
        dist = np.linalg.norm(dxy)
        if dist <= rw:  # pragma: no cover - scene constants
            raise ValueError("grippers must start outside the pipe")
        return np.arctan2(dxy[1], dxy[0]) + sign * np.arccos(rw / dist)

    a_l = tangent_angle(hl, +1.0)  # left lead touches on the -y side, arc through the +x back
    a_r = tangent_angle(hr, -1.0)
    a_l = a_l - 2 * np.pi if a_l > 0 else a_l
    th = np.linspace(a_l, a_r, 64)
    arc = np.stack([c[0] + rw * np.cos(th), c[1] + rw * np.sin(th), np.full_like(th, WRAP_Z)], 1)
    return hl, arc, hr


def tight_length(pipe_xy=PIPE_XY, starts=HAND_STARTS) -> float:
    """Length (m) of rope between the grasps when it is wrapped tight around the pipe."""
    hl, arc, hr = _wrap_path(pipe_xy, starts)
    return float(np.linalg.norm(arc[0] - hl) + np.linalg.norm(hr - arc[-1])
                 + np.linalg.norm(np.diff(arc, axis=0), axis=1).sum())


def _segments_for(length):
    return max(int(round(length / SEGMENT)), 4)


# demo rope: tight wrap + DEMO_SLACK between grasps held NOMINAL_TAIL segments from each end
DEMO_LENGTH = float(np.round(tight_length(PIPE_XY, HAND_PULL) + DEMO_SLACK
                             + 2 * NOMINAL_TAIL * SEGMENT, 3))


def _sag(lead, extra):
    """Lowers a straight lead in z along a parabola until it is ``extra`` m longer."""
    if extra <= 1e-9:
        return lead
    u = np.linspace(0.0, 1.0, len(lead))
    straight = np.linalg.norm(lead[-1] - lead[0])
    lo, hi = 0.0, 1.0
    for _ in range(60):
        h = 0.5 * (lo + hi)
        p = lead.copy()
        p[:, 2] -= 4.0 * h * u * (1.0 - u)
        if np.linalg.norm(np.diff(p, axis=0), axis=1).sum() - straight < extra:
            lo = h
        else:
            hi = h
    p = lead.copy()
    p[:, 2] -= 4.0 * lo * u * (1.0 - u)
    return p


def rope_vertices(length, tails=(NOMINAL_TAIL, NOMINAL_TAIL), pipe_xy=PIPE_XY,
                  starts=HAND_STARTS):
    """The rope's initial centreline and where the grippers hold it.

    Tails hang straight down from the grasps; the slack between the grasps
    (``length`` minus the tails minus :func:`tight_length`) is shared by the
    two leads as a parabolic sag.

    Args:
      length: total rope length (m).
      tails: segments between each end and its grasp (left, right), >= 1.
      pipe_xy: pipe axis position (m).
      starts: the grippers' positions (m).

    Returns:
      ``(vertices (n + 1, 3), grasp_vertex (2,))``: ``n`` equal segments; the
      grippers hold the rope at ``vertices[grasp_vertex]``.
    """
    n = _segments_for(length)
    seg = length / n
    tl, tr = (int(t) for t in tails)
    if tl < 1 or tr < 1 or tl + tr >= n:
        raise ValueError(f"tails must be >= 1 segment each and leave rope between them, got {tails}")
    hl, arc, hr = _wrap_path(pipe_xy, starts)
    free = length - (tl + tr) * seg
    extra = free - tight_length(pipe_xy, starts)
    if extra < 0:
        raise ValueError(f"length {length:.3f} m is too short to wrap the pipe with these tails")
    lead_l = _sag(np.linspace(hl, arc[0], 40), extra / 2)
    lead_r = _sag(np.linspace(arc[-1], hr, 40), extra / 2)
    tail_l = hl + np.outer(np.linspace(tl * seg, 0.0, 8), [0.0, 0.0, -1.0])
    tail_r = hr + np.outer(np.linspace(0.0, tr * seg, 8), [0.0, 0.0, -1.0])
    pieces = [tail_l[:-1], lead_l, arc[1:-1], lead_r, tail_r[1:]]
    path = np.concatenate(pieces)
    i_l = len(pieces[0])  # index of the left grasp (lead_l[0]) and of the right one (lead_r[-1])
    i_r = i_l + len(lead_l) + len(pieces[2]) + len(lead_r) - 1
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    # the grasp points sit at arc length tl * seg and length - tr * seg: stretch each piece of
    # the path to its nominal arc length so the resampled vertices land on them exactly
    knots_s = np.array([0.0, s[i_l], s[i_r], s[-1]])
    knots_t = np.array([0.0, tl * seg, length - tr * seg, length])
    s = np.interp(s, knots_s, knots_t)
    si = np.arange(n + 1) * seg
    verts = np.stack([np.interp(si, s, path[:, i]) for i in range(3)], axis=1)
    verts[tl] = hl
    verts[n - tr] = hr
    return verts, np.array([tl, n - tr])


class Scene(NamedTuple):
    """A rope scene: total rope ``length`` (m), grasp ``tails`` (segments), pipe offset (m)."""

    length: float
    tails: tuple
    pipe_offset: tuple


def _body_name(i, n):
    return "ropeB_first" if i == 0 else ("ropeB_last" if i == n - 1 else f"ropeB_{i}")


def build_mjcf(scene: Scene = None) -> str:
    """The MJCF text of a rope scene (default: the demo rope, nominal grasps and pipe)."""
    scene = Scene(DEMO_LENGTH, (NOMINAL_TAIL, NOMINAL_TAIL), (0.0, 0.0)) if scene is None else scene
    pipe = np.asarray(PIPE_XY) + np.asarray(scene.pipe_offset, float)
    verts, grasp = rope_vertices(scene.length, scene.tails, pipe)
    n = len(verts) - 1
    # a grasp at vertex i holds the segment body starting there (the last vertex: the last body)
    bodies = [min(int(g), n - 1) for g in grasp]
    vert_text = " ".join(f"{v:.6f}" for v in verts.ravel())
    half = 0.5 * (PIPE_Z[1] - PIPE_Z[0])
    welds = "\n".join(f'    <weld name="grasp_{h}" body1="hand_{h}" body2="{_body_name(b, n)}" '
                      f'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
                      for h, b in zip(dfm.HANDS, bodies))
    return f"""<mujoco model="rope_pipe">
  <!-- Generated by tpsn_jax.sim.rope_pipe.build_mjcf: rope {scene.length:.3f} m, grasps
       {scene.tails[0]}/{scene.tails[1]} segments from the ends, pipe offset {scene.pipe_offset}. -->
  <compiler autolimits="true"/>
  <extension><plugin plugin="mujoco.elasticity.cable"/></extension>
  <option timestep="{DT:g}" integrator="implicitfast" solver="Newton" iterations="20"
          cone="pyramidal"/>
  <worldbody>
    <light pos="0.5 0 2.0" dir="0 0 -1"/>
    <geom name="table" type="box" pos="0.55 0 -0.02" size="0.5 0.6 0.02" rgba="0.6 0.45 0.3 1"
          contype="2" conaffinity="1" friction="{FRICTION:g}"/>
    <geom name="pipe" type="cylinder" size="{PIPE_RADIUS:g} {half:g}"
          pos="{pipe[0]:.6g} {pipe[1]:.6g} {PIPE_Z[0] + half:.6g}" rgba="0.85 0.85 0.8 1"
          contype="2" conaffinity="1" friction="{FRICTION:g}"/>
{dfm.grippers_mjcf(verts[grasp])}
    <composite prefix="rope" type="cable" vertex="{vert_text}" initial="free">
      <plugin plugin="mujoco.elasticity.cable">
        <config key="twist" value="{ROPE_BEND:g}"/>
        <config key="bend" value="{ROPE_BEND:g}"/>
      </plugin>
      <joint kind="main" damping="{ROPE_DAMPING:g}"/>
      <geom type="capsule" size="{ROPE_RADIUS:g}" density="{ROPE_DENSITY:g}" contype="1"
            conaffinity="2" condim="3" friction="{FRICTION:g}" rgba="0.8 0.3 0.1 1"/>
    </composite>
  </worldbody>
  <equality>
{welds}
  </equality>
  <actuator>
{dfm.actuators_mjcf()}
  </actuator>
</mujoco>
"""


def model_path():
    """Path of the shipped ``assets/rope_pipe.xml`` (the demo scene)."""
    import pathlib

    from tpsn_jax._src.assets import asset_path

    path = asset_path("rope_pipe.xml")
    if not path.is_file():
        path = pathlib.Path(__file__).resolve().parents[2] / "assets" / "rope_pipe.xml"
    return path


def load_model(scene: Scene = None):
    """``mujoco.MjModel`` of a scene (default: the shipped demo scene)."""
    import mujoco

    text = model_path().read_text() if scene is None else build_mjcf(scene)
    return mujoco.MjModel.from_xml_string(text)


def _rope_points(m, d):
    """``(n + 1, 3)`` rope vertices: segment body origins and the far end of the last one."""
    import mujoco

    first = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ropeB_first")
    last = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ropeB_last")
    pts = d.xpos[first:last + 1]
    tip = d.xpos[last] + d.xmat[last].reshape(3, 3)[:, 0] * m.body_pos[last][0]
    return np.concatenate([pts, tip[None]])


class Start(NamedTuple):
    """A settled scene at the stage start.

    Attributes:
      scene: the :class:`Scene`.
      model, data: ``mujoco.MjModel`` / ``mujoco.MjData`` (copied per episode).
      starts: ``(2, 3)`` gripper positions (m).
      rope: ``(n + 1, 3)`` rope vertices (m).
      on_pipe: whether the rope is still on the pipe after the settle (a valid scene).
    """

    scene: Scene
    model: object
    data: object
    starts: np.ndarray
    rope: np.ndarray
    on_pipe: bool


def pipe_xy(scene: Scene) -> np.ndarray:
    """``(2,)`` pipe axis position of ``scene`` (m)."""
    return np.asarray(PIPE_XY, float) + np.asarray(scene.pipe_offset, float)


def settle(scene: Scene) -> Start:
    """Builds ``scene`` and lets it settle for :data:`SETTLE_S` with the grippers still."""
    import mujoco

    m = load_model(scene) if scene != demo_scene() else load_model()
    d = mujoco.MjData(m)
    starts = np.asarray(HAND_STARTS, float)
    for _ in range(int(round(SETTLE_S / DT))):
        d.ctrl[:6] = 0.0
        mujoco.mj_step(m, d)
    d.time = 0.0
    rope = _rope_points(m, d)
    on = bool(np.asarray(_on_pipe_jit(rope, pipe_xy(scene))[0]))
    return Start(scene, m, d, starts, rope, on)


def demo_scene() -> Scene:
    return Scene(DEMO_LENGTH, (NOMINAL_TAIL, NOMINAL_TAIL), (0.0, 0.0))


def cloud(start: Start) -> np.ndarray:
    """What a depth sensor reports at the stage start: rope centreline every 2 cm + pipe points.

    Returns:
      ``(N, 3)`` points (m): the rope polyline resampled every 2 cm, and 24
      points on the pipe (6 around x 4 heights).
    """
    rope = start.rope
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rope, axis=0), axis=1))])
    si = np.arange(0.0, s[-1] + 1e-9, 0.02)
    pts = np.stack([np.interp(si, s, rope[:, i]) for i in range(3)], axis=1)
    c = pipe_xy(start.scene)
    ang = np.arange(6) * np.pi / 3
    zs = np.linspace(PIPE_Z[0] + 0.05, PIPE_Z[1] - 0.05, 4)
    pipe = np.array([[c[0] + PIPE_RADIUS * np.cos(a), c[1] + PIPE_RADIUS * np.sin(a), z]
                     for z in zs for a in ang])
    return np.concatenate([pts, pipe])


# ---- metrics (traceable) -------------------------------------------------------------


def rope_on_pipe(points_p3, pipe_xy, margin=ON_PIPE_MARGIN, min_bins=ON_PIPE_BINS):
    """Whether the rope still wraps the back of the pipe (traceable; ``vmap`` over episodes).

    A rope point *touches* the pipe if it lies within ``margin`` of the pipe's
    surface (axis distance below pipe + rope radius + margin) between the
    pipe's lower end and top.  The rope is on the pipe if touching points fall
    in at least ``min_bins`` of the six 30-degree bins of the pipe's back half
    (angles within 90 degrees of ``+x``, away from the grippers).

    Args:
      points_p3: ``(P, 3)`` rope centreline points (m).
      pipe_xy: ``(2,)`` pipe axis position (m).
      margin: distance beyond the pipe and rope surfaces that counts as touching (m).
      min_bins: bins of the back half that must hold a touching point.

    Returns:
      ``(on_pipe bool, bins int32, height)``: ``bins`` counts the back-half bins
      hit; ``height`` is the mean z of all touching points (NaN when none).
    """
    p = jnp.asarray(points_p3)
    c = jnp.asarray(pipe_xy, p.dtype)
    rel = p[:, :2] - c
    r = jnp.sqrt(jnp.sum(rel * rel, axis=-1))
    near = ((r < PIPE_RADIUS + ROPE_RADIUS + margin) & (p[:, 2] > PIPE_Z[0])
            & (p[:, 2] < PIPE_Z[1]))
    ang = jnp.arctan2(rel[:, 1], rel[:, 0])  # 0 = straight behind the pipe (+x)
    back = near & (jnp.abs(ang) < jnp.pi / 2)
    b = jnp.clip(jnp.floor((ang + jnp.pi / 2) / (jnp.pi / 6)).astype(jnp.int32), 0, 5)
    hit = jnp.zeros(6, bool).at[b].max(back)
    bins = jnp.sum(hit).astype(jnp.int32)
    count = jnp.sum(near)
    height = jnp.where(count > 0, jnp.sum(jnp.where(near, p[:, 2], 0.0)) / jnp.maximum(count, 1),
                       jnp.nan)
    return bins >= min_bins, bins, height


def end_tension(tension_w2, window=END_WINDOW):
    """Rope tension at the end: per-hand mean over the last ``window`` s, then the smaller (N)."""
    t = jnp.asarray(tension_w2)
    k = max(int(round(window / dfm.CONTROL_DT)), 1)
    return jnp.min(jnp.mean(t[-k:], axis=0))


# ---- demonstrations ----------------------------------------------------------------------


class DemoSpec(NamedTuple):
    """One demonstration's variation: grasp ``tails`` (segments), pull ``force`` (N),
    pull ``start`` (s), ``pipe_jitter`` (m)."""

    tails: tuple
    force: float
    start: float
    pipe_jitter: tuple


DEMO_SPECS = (
    DemoSpec((3, 3), 10.0, 2.40, (0.0, 0.0)),
    DemoSpec((1, 4), 8.5, 2.20, (0.008, -0.005)),
    DemoSpec((5, 2), 11.5, 2.50, (-0.006, 0.007)),
    DemoSpec((2, 1), 9.5, 2.30, (0.004, 0.009)),
    DemoSpec((4, 5), 10.5, 2.60, (-0.009, -0.004)),
)


def lead_in(t):
    """``(2, 3)`` gripper positions of the lead-in at time ``t`` (s): a cosine blend
    from :data:`HAND_STARTS` to :data:`HAND_PULL` over :data:`LEAD_IN`."""
    a = np.clip((t - LEAD_IN[0]) / (LEAD_IN[1] - LEAD_IN[0]), 0.0, 1.0)
    a = 0.5 - 0.5 * np.cos(np.pi * a)
    return (1.0 - a) * np.asarray(HAND_STARTS, float) + a * np.asarray(HAND_PULL, float)


def teacher_policy(spec: DemoSpec, starts_23):
    """The kinesthetic teacher: the lead-in, then it holds ``x, z`` and pulls each end out
    sideways (``-y`` / ``+y``) with ``spec.force`` from ``spec.start`` on."""
    starts = np.asarray(starts_23, float)
    out = np.array([-1.0, 1.0])

    def policy(k, q_obs, qd_obs, m=None, d=None):
        t = k * DT
        servo = lead_in(t) - starts
        force = np.zeros((2, 3))
        if t >= spec.start:
            ramp = min((t - spec.start) / PULL_RAMP, 1.0)
            servo[:, 1] = q_obs[:, 1] - starts[:, 1]  # the y servo only damps (kv)
            force[:, 1] = (out * spec.force * ramp
                           + (dfm.SERVO_KV - TEACHER_DAMPING) * qd_obs[:, 1])
        return servo, force
    return policy


def _probe(hand_eq):
    def probe(m, d):
        return dict(tension=np.array([np.linalg.norm(dfm.equality_force(m, d, e))
                                      for e in hand_eq]))
    return probe


def episode(start: Start, policy, servo_scale=1.0, n_waypoints=N_WAYPOINTS):
    """One episode from a settled scene (the start state is copied, not changed).

    Args:
      start: :class:`Start`.
      policy: a :func:`~tpsn_jax.sim.deformable.simulate` policy.
      servo_scale: scale of the default servo gains.
      n_waypoints: episode length in 20 Hz control steps.

    Returns:
      ``(record, rope (n + 1, 3))``: the :class:`~tpsn_jax.sim.deformable.Record`
      (probe ``"tension"``: ``(W, 2)`` weld force per gripper, N) and the final
      rope vertices.
    """
    import mujoco

    m = copy.copy(start.model)
    dfm.set_servo_scale(m, servo_scale)
    d = copy.copy(start.data)
    eq = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{h}") for h in dfm.HANDS]
    rec = dfm.simulate(m, d, policy, n_waypoints, STEPS_PER_WAYPOINT, start.starts,
                       probe=_probe(eq))
    return rec, _rope_points(m, d)


def record_demonstrations(specs=DEMO_SPECS, progress=None,
                          n_waypoints=N_WAYPOINTS) -> dfm.Demonstrations:
    """Teacher runs, then their high-gain replays in the identical (settled) demo scenes.

    Args:
      specs: the demonstrations' :class:`DemoSpec`.
      progress: optional callable taking status lines.
      n_waypoints: stage length in control steps (shorter only for tests).

    Returns:
      :class:`~tpsn_jax.sim.deformable.Demonstrations` (probe ``"tension"``
      ``(K, W, 2)`` of the replays).
    """
    teach, pos, frc, clouds, tens, fin = [], [], [], [], [], []
    for i, spec in enumerate(specs):
        scene = Scene(DEMO_LENGTH, tuple(spec.tails), tuple(spec.pipe_jitter))
        start = settle(scene)
        t_rec, _ = episode(start, teacher_policy(spec, start.starts), n_waypoints=n_waypoints)
        ctrl = dfm.kinematic_controller(t_rec.hand_pos)
        r_rec, _ = episode(start, dfm.controller_policy(ctrl, start.starts, STEPS_PER_WAYPOINT),
                           servo_scale=dfm.REPLAY_SCALE, n_waypoints=n_waypoints)
        teach.append(t_rec.hand_pos)
        pos.append(r_rec.hand_pos)
        frc.append(r_rec.hand_force)
        tens.append(r_rec.probe["tension"])
        clouds.append(cloud(start))
        fin.append(t_rec.finite and r_rec.finite)
        if progress:
            progress(f"demo {i}: teacher end tension {float(end_tension(t_rec.probe['tension'])):.1f} N, "
                     f"replay {float(end_tension(r_rec.probe['tension'])):.1f} N")
    n = min(len(c) for c in clouds)
    if any(len(c) != n for c in clouds):  # pragma: no cover - same rope length in every demo
        raise RuntimeError("demo clouds differ in size")
    return dfm.Demonstrations(tuple(specs), np.stack(teach), np.stack(pos), np.stack(frc),
                              np.stack(clouds), dict(tension=np.stack(tens)), np.array(fin))


# ---- test episodes -----------------------------------------------------------------------


class Outcome(NamedTuple):
    """One test episode.

    Attributes:
      controller: ``"kinematic"`` or ``"impedance"``.
      on_pipe, bins, loop_height: :func:`rope_on_pipe` of the final rope.
      tension: :func:`end_tension` (N).
      success: on the pipe and tension >= :data:`TAUT_TENSION`.
      finite: the simulation stayed finite.
      hand_pos: ``(W, 2, 3)`` gripper positions (m).
      tension_w2: ``(W, 2)`` weld force per gripper (N).
    """

    controller: str
    on_pipe: bool
    bins: int
    loop_height: float
    tension: float
    success: bool
    finite: bool
    hand_pos: np.ndarray
    tension_w2: np.ndarray


def run_scene(demos, scene: Scene, n_waypoints=N_WAYPOINTS):
    """Settles ``scene``, transfers the demos (:func:`~tpsn_jax.sim.deformable.transfer`),
    runs both controllers.

    Returns:
      ``(start, transfer, [kinematic Outcome, impedance Outcome])``.
    """
    start = settle(scene)
    tr = dfm.transfer(demos, cloud(start))
    outs = []
    for name, ctrl in (("kinematic", dfm.kinematic_controller(tr.baseline)),
                       ("impedance", dfm.impedance_controller(tr.mean, tr.kp, tr.kv, tr.u_ff))):
        rec, rope = episode(start, dfm.controller_policy(ctrl, start.starts, STEPS_PER_WAYPOINT),
                            servo_scale=ctrl.servo_scale, n_waypoints=n_waypoints)
        on, bins, height = (np.asarray(a) for a in _on_pipe_jit(rope, pipe_xy(scene)))
        ten = float(end_tension(rec.probe["tension"])) if rec.finite else float("nan")
        on = bool(on) and rec.finite
        outs.append(Outcome(name, on, int(bins), float(height), ten,
                            on and ten >= TAUT_TENSION, rec.finite, rec.hand_pos,
                            rec.probe["tension"]))
    return start, tr, outs


_on_pipe_jit = jax.jit(rope_on_pipe)

LONGER = (0.0, 0.03, 0.06, 0.09, 0.12)
PLACEMENTS = ((0.0, 0.0), (0.02, 0.0), (-0.02, 0.0), (0.0, 0.02), (0.0, -0.02))
EXPERIMENT_SCENES = {
    "full": tuple(Scene(round(DEMO_LENGTH + dl, 3), (NOMINAL_TAIL, NOMINAL_TAIL), p)
                  for dl in LONGER for p in PLACEMENTS),
    "quick": tuple(Scene(round(DEMO_LENGTH + dl, 3), (NOMINAL_TAIL, NOMINAL_TAIL), (0.0, 0.0))
                   for dl in LONGER),
    "toy": (Scene(round(DEMO_LENGTH + 0.12, 3), (NOMINAL_TAIL, NOMINAL_TAIL), (0.0, 0.0)),),
}
GAINS_SCENE = Scene(round(DEMO_LENGTH + 0.06, 3), (NOMINAL_TAIL, NOMINAL_TAIL), (0.0, 0.0))


def gain_summary(kp_w233):
    """Median learned side-to-side gain ``K_p,yy`` per hand before the pull and while tightening."""
    kp = np.asarray(kp_w233)
    return dict(before_pull_kyy=[dfm.segment_median(kp[:, h, 1, 1], *BEFORE_PULL) for h in range(2)],
                tightening_kyy=[dfm.segment_median(kp[:, h, 1, 1], *TIGHTENING) for h in range(2)],
                tightening_kxx=[dfm.segment_median(kp[:, h, 0, 0], *TIGHTENING) for h in range(2)],
                tightening_kzz=[dfm.segment_median(kp[:, h, 2, 2], *TIGHTENING) for h in range(2)])


# ---- the experiment ---------------------------------------------------------------------


def _demo_rows(demos):
    rows = []
    for k, spec in enumerate(demos.specs):
        ten = demos.probe["tension"][k]
        rows.append(dict(tails_segments=list(spec.tails), teacher_force_n=spec.force,
                         pull_start_s=spec.start, pipe_jitter_m=list(spec.pipe_jitter),
                         replay_end_tension_n=float(end_tension(ten)),
                         final_positions_m=np.round(demos.positions[k, -1], 4).tolist(),
                         final_forces_n=np.round(demos.forces[k, -1], 3).tolist(),
                         finite=bool(demos.finite[k])))
    return rows


def run_experiment(mode: str, out: str, progress=print) -> dict:
    """Records the demonstrations, runs both controllers on the mode's scenes, writes the outputs.

    Args:
      mode: ``"full"`` (5 lengths x 5 pipe placements), ``"quick"`` (5 lengths)
        or ``"toy"`` (one scene).
      out: output folder; ``rope.json``, ``rope.md``, ``rope_gains.png``,
        ``rope_tension.png`` and ``rope_gains_scene.npz`` (the gain figure's
        aligned demonstrations and learned law) are written there.
      progress: a callable taking status lines.

    Returns:
      The summary dict (also in ``rope.json``).
    """
    import os
    import platform
    import time

    if mode not in EXPERIMENT_SCENES:
        raise ValueError(f"mode must be one of {tuple(EXPERIMENT_SCENES)}, got {mode!r}")
    scenes = EXPERIMENT_SCENES[mode]
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    progress(f"recording {len(DEMO_SPECS)} demonstrations (teacher + high-gain replay, C MuJoCo)")
    demos = record_demonstrations(progress=lambda m: progress("  " + m))
    t1 = time.perf_counter()
    rows, gains, profile, tension_curves = [], [], None, []
    for i, scene in enumerate(scenes):
        start, tr, outs = run_scene(demos, scene)
        g = gain_summary(tr.kp)
        gains.append(dict(extra_length_m=round(scene.length - DEMO_LENGTH, 3),
                          pipe_offset_m=list(scene.pipe_offset), **g))
        for o in outs:
            rows.append(dict(controller=o.controller, rope_length_m=scene.length,
                             extra_length_m=round(scene.length - DEMO_LENGTH, 3),
                             pipe_offset_m=list(scene.pipe_offset), valid=start.on_pipe,
                             reference_demo=tr.reference, on_pipe=o.on_pipe, bins=o.bins,
                             loop_height_m=None if np.isnan(o.loop_height) else o.loop_height,
                             end_tension_n=o.tension, success=o.success and start.on_pipe,
                             finite=o.finite,
                             final_positions_m=np.round(o.hand_pos[-1], 4).tolist()))
            tension_curves.append((scene.length - DEMO_LENGTH, o.controller,
                                   np.min(o.tension_w2, axis=1)))
        if scene == GAINS_SCENE or (profile is None and i == len(scenes) - 1):
            profile = dict(extra_length_m=round(scene.length - DEMO_LENGTH, 3),
                           pipe_offset_m=list(scene.pipe_offset),
                           prior_ablation_tightening_kyy=dfm.prior_ablation(tr, TIGHTENING),
                           diagnostics_tightening=dfm.gain_diagnostics(tr, TIGHTENING),
                           kp_diagonal_n_per_m=np.round(np.diagonal(tr.kp, axis1=-2, axis2=-1),
                                                        2).tolist(),
                           feed_forward_n=np.round(tr.u_ff, 3).tolist())
            profile_arrays = (tr.kp, tr.u_ff, scene)
            np.savez_compressed(os.path.join(out, "rope_gains_scene.npz"),
                                aligned_pos=tr.aligned_pos, aligned_force=tr.aligned_force,
                                kp=tr.kp, kv=tr.kv, u_ff=tr.u_ff, mean=tr.mean,
                                baseline=tr.baseline)
        progress(f"scene {i + 1}/{len(scenes)}: +{100 * (scene.length - DEMO_LENGTH):.0f} cm, "
                 f"pipe {scene.pipe_offset}: " + ", ".join(
                     f"{o.controller} {'ok' if o.success else 'FAIL'} ({o.tension:.1f} N, "
                     f"{'on' if o.on_pipe else 'off'})" for o in outs))
    t2 = time.perf_counter()
    summary = dict(episodes=rows, demos=_demo_rows(demos), learned=gains, gain_profile=profile,
                   meta=dict(task="rope_pipe", mode=mode, scenes=len(scenes),
                             episodes=2 * len(scenes), demo_length_m=DEMO_LENGTH,
                             stage_s=N_WAYPOINTS * dfm.CONTROL_DT, dt_s=DT,
                             taut_tension_n=TAUT_TENSION, kp0_n_per_m=dfm.KP0,
                             kv0_ns_per_m=dfm.KV0, servo_kp_n_per_m=dfm.SERVO_KP,
                             replay_scale=dfm.REPLAY_SCALE, pd_floor=dfm.PD_FLOOR,
                             before_pull_s=list(BEFORE_PULL), tightening_s=list(TIGHTENING),
                             simulator="MuJoCo C " + _mujoco_version(), demos_s=round(t1 - t0, 1),
                             test_s=round(t2 - t1, 1),
                             machine=platform.processor() or platform.machine(),
                             cpu_count=os.cpu_count()))
    dfm.write_json(os.path.join(out, "rope.json"), summary)
    dfm.write_text(os.path.join(out, "rope.md"),
                   f"# Tightening a rope around a pipe ({mode}: {len(scenes)} scenes x 2 "
                   f"controllers, C MuJoCo)\n\n{table_markdown(summary)}\n")
    kp, uff, gscene = profile_arrays
    dfm.plot_gains(kp, os.path.join(out, "rope_gains.png"),
                   f"Learned position gains, rope {100 * (gscene.length - DEMO_LENGTH):+.0f} cm "
                   f"longer than the demos (reference timeline)",
                   segments=((*BEFORE_PULL, "lead-in"), (*TIGHTENING, "tightening")),
                   force_w23=uff)
    plot_tension(tension_curves, demos, os.path.join(out, "rope_tension.png"))
    return summary


def _mujoco_version():
    import mujoco

    return mujoco.__version__


def table_markdown(summary: dict) -> str:
    """Per extra rope length: successes, on-pipe counts and end tensions of both controllers."""
    rows = [r for r in summary["episodes"] if r["valid"]]
    extras = sorted({r["extra_length_m"] for r in rows})
    lines = ["| rope longer by | scenes | kinematic: success | on pipe | end tension (N, median) | "
             "impedance: success | on pipe | end tension (N, median) |",
             "|---|---|---|---|---|---|---|---|"]
    for e in extras:
        cells = []
        for name in ("kinematic", "impedance"):
            sel = [r for r in rows if r["extra_length_m"] == e and r["controller"] == name]
            ten = np.array([r["end_tension_n"] for r in sel], float)
            cells += [f"{sum(r['success'] for r in sel)}/{len(sel)}",
                      f"{sum(r['on_pipe'] for r in sel)}/{len(sel)}", f"{np.nanmedian(ten):.1f}"]
        n = len([r for r in rows if r["extra_length_m"] == e]) // 2
        lines.append(f"| {100 * e:.0f} cm | {n} | " + " | ".join(cells) + " |")
    longer = [r for r in rows if r["extra_length_m"] > 0]
    tot = {name: (sum(r["success"] for r in longer if r["controller"] == name),
                  sum(1 for r in longer if r["controller"] == name))
           for name in ("kinematic", "impedance")}
    lines.append("")
    lines.append(f"Longer ropes, all placements: kinematic {tot['kinematic'][0]}/{tot['kinematic'][1]}, "
                 f"impedance {tot['impedance'][0]}/{tot['impedance'][1]} successes (on the pipe and "
                 f"end tension >= {TAUT_TENSION:g} N, the smaller of the two hands).")
    invalid = [r for r in summary["episodes"] if not r["valid"]]
    if invalid:
        lines.append(f"{len(invalid) // 2} scene(s) started with the rope off the pipe (not counted).")
    demos = summary["demos"]
    lines.append("")
    lines.append("Demonstrations replayed in their own scene: end tension "
                 + ", ".join(f"{d['replay_end_tension_n']:.1f}" for d in demos) + " N.")
    learned = summary["learned"]
    if learned:
        def span(key, h):
            v = np.array([g[key][h] for g in learned])
            return f"{v.min():.0f}-{v.max():.0f}" if round(v.min()) != round(v.max()) else f"{v.min():.0f}"

        lines.append("")
        lines.append("Learned side-to-side gain K_p,yy (median over the segment of the reference "
                     "timeline; range over the scenes), left / right gripper: lead-in "
                     f"{span('before_pull_kyy', 0)} / {span('before_pull_kyy', 1)} N/m, tightening "
                     f"{span('tightening_kyy', 0)} / {span('tightening_kyy', 1)} N/m (prior "
                     f"{summary['meta']['kp0_n_per_m']:g} N/m).")
    lines += dfm.ablation_lines(summary.get("gain_profile") or {}, "prior_ablation_tightening_kyy",
                             "tightening")
    lines += dfm.diagnostics_lines((summary.get("gain_profile") or {}).get(
        "diagnostics_tightening"), "tightening")
    return "\n".join(lines)


def plot_tension(curves, demos, path):
    """Rope tension (smaller hand) over time: both controllers per extra length, and the demos."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    extras = sorted({c[0] for c in curves})
    fig, axes = plt.subplots(1, len(extras), figsize=(3.2 * len(extras), 3.2), sharey=True,
                             squeeze=False)
    for ax, e in zip(axes[0], extras):
        for k in range(len(demos.specs)):
            t = np.arange(demos.probe["tension"].shape[1]) * dfm.CONTROL_DT
            ax.plot(t, np.min(demos.probe["tension"][k], axis=1), color="0.75", lw=0.7,
                    label="demos (own scene)" if k == 0 else None)
        for name, color in (("kinematic", "tab:red"), ("impedance", "tab:blue")):
            sel = [c[2] for c in curves if c[0] == e and c[1] == name]
            t = np.arange(len(sel[0])) * dfm.CONTROL_DT
            for j, y in enumerate(sel):
                ax.plot(t, y, color=color, lw=1.0, alpha=0.7, label=name if j == 0 else None)
        ax.axhline(TAUT_TENSION, color="k", ls=":", lw=0.8)
        ax.set_title(f"rope {100 * e:+.0f} cm", fontsize=9)
        ax.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("tension, smaller hand (N)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
