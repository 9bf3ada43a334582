r"""Straightening and folding towels larger than in the demonstrations (seed 001 §2.6, Fig. 2.8).

The seed: "The demonstrations were recorded on a towel 68 by 42 cm in size, and
testing was done on towels 68 by 42 cm, 76 by 45 cm, and 90 by 42 cm in size.
While the kinematic baseline was unable to even straighten the towel, our
method was able to consistently straighten and fold each towel"; "Towel
folding has two stages: straightening and folding"; "smoothing out the
wrinkles flattens a towel".

**Scene** (:func:`build_mjcf`; the demo towel ships as ``assets/towel.xml``): a
table top (a plane at z = 0, friction 0.8: one contact per vertex, an order of
magnitude cheaper than a box's per-triangle contacts) and a towel: a MuJoCo
``flexcomp`` grid (2-D flex, vertices about 4 cm apart, 0.4 kg/m^2, inextensible edges as flex
edge equality constraints, no bending stiffness, no self-collision: layers
pass through each other, which the metrics below, horizontal positions only,
do not see).  The two free grippers of :mod:`tpsn_jax.sim.deformable` hold the
two corners of a long edge (a ``connect`` equality from the corner vertex to a
point ``inset`` m outward along the edge from the gripper: a grasp ``inset`` m
in from the corner, below the grid's resolution).  Every scene first hangs the
towel: it starts as a vertical sheet held at full width, the grippers move in
to 20 cm either side of the middle over 1 s and everything settles for 1 s
(the state the pick-up stage leaves).  The towel's long edge runs along
``y`` (side to side), the hanging sheet in the plane ``x = 0.55``.

**The task** (9.5 s) in the seed's two stages.  Stage 1 (0-5.5 s): *straighten*:
pull the held corners apart (from about 0.5 s); *lay down* (2-5.5 s): lower the
towel until its free edge touches the table, swing the held edge down towards
the robot on an arc about the free edge (the towel is never pushed down onto
itself, so it lays down instead of buckling) and drag it until the towel lies
flat; stage 2 (5.5-9.5 s), *fold*: carry the held edge over on a half circle
to the opposite edge;
release at 8 s, lift the grippers, settle.  The demonstrations are recorded
in one go; each test episode transfers stage 1 from the hung towel's cloud
and stage 2 from the towel as stage 1 left it (the seed stores "point cloud
of the scene at the beginning of each stage"; :func:`staged_episode`).

**Demonstrations** (:data:`DEMO_SPECS`, 68 x 42 cm towel; natural variation):
grasp insets 0-4 cm per corner, the teacher's pull 2.6-3.4 N, pull start
0.4-0.6 s.  The teacher pulls the corners apart sideways with its force from
the pull start to the release (15 N s/m of damping along the pull), and
places ``x, z`` on the keyframed path; it *looks* at the towel twice: the drag
ends 0.98 towel heights from the free edge's position at 5 s, and the fold
ends 1 cm beyond the free edge's position at 5.5 s.

**Test scenes** (:data:`EXPERIMENT_SCENES`): the three towels of the seed, each
with 7 grasp-inset pairs (0-4 cm): 21 scenes, 14 with a larger towel, both
controllers on each.

**Metrics, fixed before running** (:func:`covered_fraction`, :func:`fold_error`):

* *flatness* at the end of the lay-down (5.5 s): the area the towel covers seen
  from above divided by its true area (:data:`FLAT_ENOUGH` = 0.85 counts as
  straightened; the held edge is still lifted, so one of the grid's 10-11 rows
  need not lie flat);
* *fold-edge error* at the end: the mean horizontal distance between each
  vertex of the held edge and its partner on the opposite edge (a perfect fold
  in half: 0); :data:`FOLD_TOLERANCE` = 5 cm counts as folded;
* *success*: straightened and folded.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import deformable as dfm

DT = 0.002
STEPS_PER_WAYPOINT = int(round(dfm.CONTROL_DT / DT))
N_WAYPOINTS = 190  # 9.5 s
STAGE1 = 110  # waypoints of stage 1 (straighten and lay down, 0-5.5 s); stage 2 (fold) is the rest
BLEND = 5  # waypoints over which a stage's trajectory starts from where the grippers are
GRID = 0.04  # nominal vertex spacing (m)
AREAL_DENSITY = 0.4  # kg/m^2 (a terry towel)
FRICTION = 0.8
HANG_X = 0.55
HANG_Z = 0.70  # height of the held edge while hanging
HAND_STARTS = ((HANG_X, -0.20, HANG_Z), (HANG_X, 0.20, HANG_Z))
HANG_S = (1.0, 1.0)  # s: grippers move in, then settle
DEMO_SIZE = (0.68, 0.42)
TEST_SIZES = ((0.68, 0.42), (0.76, 0.45), (0.90, 0.42))
PULL_RAMP = 0.3
TEACHER_DAMPING = 15.0
RELEASE_S = 8.0
FLAT_AT_S = 5.5
FLAT_ENOUGH = 0.85
FOLD_TOLERANCE = 0.05  # m
COVER_RES = 0.005  # m raster of the coverage metric
COVER_BOX = ((HANG_X - 0.75, -0.65), (HANG_X + 0.25, 0.65))  # (x, y) min / max of the raster


# ---- scene -------------------------------------------------------------------------------


class Scene(NamedTuple):
    """A towel scene: ``size`` (width along the held edge, height) in m, grasp ``insets`` (m)."""

    size: tuple
    insets: tuple


def grid_counts(size):
    """Vertex counts ``(nx, ny)`` along the width and the height (spacing about :data:`GRID`)."""
    w, h = (float(a) for a in size)
    return int(round(w / GRID)) + 1, int(round(h / GRID)) + 1


def vertex_index(ix, iy, ny):
    """Flex vertex index of grid column ``ix`` (along the width), row ``iy`` (``ny - 1``: held edge)."""
    return ix * ny + iy


def build_mjcf(scene: Scene = None) -> str:
    """The MJCF text of a towel scene (default: the demo towel with 2 cm insets)."""
    scene = Scene(DEMO_SIZE, (0.02, 0.02)) if scene is None else scene
    w, h = (float(a) for a in scene.size)
    nx, ny = grid_counts(scene.size)
    corners = (vertex_index(0, ny - 1, ny), vertex_index(nx - 1, ny - 1, ny))
    anchors = ((0.0, -scene.insets[0], 0.0), (0.0, scene.insets[1], 0.0))
    connects = "\n".join(
        f'    <connect name="grasp_{hd}" body1="hand_{hd}" body2="towel_{c}" anchor="{dfm._vec(a)}" '
        f'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
        for hd, c, a in zip(dfm.HANDS, corners, anchors))
    mass = AREAL_DENSITY * w * h
    return f"""<mujoco model="towel">
  <!-- Generated by tpsn_jax.sim.towel.build_mjcf: towel {w:.2f} x {h:.2f} m ({nx} x {ny}
       vertices), grasps {scene.insets[0]:.3f} / {scene.insets[1]:.3f} m in from the corners. -->
  <compiler autolimits="true"/>
  <option timestep="{DT:g}" integrator="implicitfast" solver="Newton" iterations="20"/>
  <size memory="100M"/>
  <worldbody>
    <light pos="0.5 0 2.0" dir="0 0 -1"/>
    <geom name="table" type="plane" pos="0.45 0 0" size="0.6 0.8 0.05" rgba="0.6 0.45 0.3 1"
          friction="{FRICTION:g}"/>
{dfm.grippers_mjcf(HAND_STARTS)}
    <flexcomp name="towel" type="grid" count="{nx} {ny} 1" spacing="{w / (nx - 1):.6g} {h / (ny - 1):.6g} 0.01"
              pos="0 0 1.5" radius="0.004" dim="2" mass="{mass:.6g}" rgba="0.3 0.5 0.8 1">
      <contact condim="3" selfcollide="none" solref="0.01 1" friction="{FRICTION:g}"/>
      <edge equality="true" damping="0.01" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    </flexcomp>
  </worldbody>
  <equality>
{connects}
  </equality>
  <actuator>
{dfm.actuators_mjcf()}
  </actuator>
</mujoco>
"""


def model_path():
    """Path of the shipped ``assets/towel.xml`` (the demo towel)."""
    import pathlib

    from tpsn_jax._src.assets import asset_path

    path = asset_path("towel.xml")
    if not path.is_file():
        path = pathlib.Path(__file__).resolve().parents[2] / "assets" / "towel.xml"
    return path


def demo_scene() -> Scene:
    return Scene(DEMO_SIZE, (0.02, 0.02))


def load_model(scene: Scene = None):
    """``mujoco.MjModel`` of a scene (default: the shipped demo towel)."""
    import mujoco

    text = model_path().read_text() if scene is None else build_mjcf(scene)
    return mujoco.MjModel.from_xml_string(text)


def _vertex_slots(m):
    """qpos address of every flex vertex's three slide joints, and the vertex bodies' positions."""
    bodies = m.flex_vertbodyid[:m.flex_vertnum[0]]
    adr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in bodies])
    return adr, m.body_pos[bodies]


def vertical_sheet(scene: Scene):
    """``(V, 3)`` vertex positions of the towel hanging flat from its held edge at full width.

    A 1 cm bow out of the plane breaks the symmetry so the sheet can buckle.
    """
    w, h = (float(a) for a in scene.size)
    nx, ny = grid_counts(scene.size)
    ix, iy = np.divmod(np.arange(nx * ny), ny)
    u = ix * w / (nx - 1)
    down = (ny - 1 - iy) * h / (ny - 1)
    x = HANG_X + 0.01 * np.sin(np.pi * u / w) * (0.3 + down / h)
    return np.stack([x, u - w / 2, HANG_Z - down], axis=1)


class Start(NamedTuple):
    """A hung towel at the stage start: scene, model, data, gripper starts (2, 3), vertices (V, 3)."""

    scene: Scene
    model: object
    data: object
    starts: np.ndarray
    vertices: np.ndarray


def hang(scene: Scene) -> Start:
    """Builds ``scene``, hangs the towel (:data:`HANG_S`) and returns the stage-start state."""
    import mujoco

    m = load_model() if scene == demo_scene() else load_model(scene)
    d = mujoco.MjData(m)
    adr, base = _vertex_slots(m)
    sheet = vertical_sheet(scene)
    for a, b, p in zip(adr, base, sheet):
        d.qpos[a:a + 3] = p - b
    eq = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{hd}") for hd in dfm.HANDS]
    m.eq_data[eq, 3:6] = 0.0  # the corner vertex itself (not its reference-pose offset)
    starts = np.asarray(HAND_STARTS, float)
    w = float(scene.size[0])
    wide = np.array([[HANG_X, -w / 2 + scene.insets[0], HANG_Z],
                     [HANG_X, w / 2 - scene.insets[1], HANG_Z]])
    dofs = dfm.hand_dofs(m)
    d.qpos[dofs.ravel()] = (wide - starts).ravel()
    mujoco.mj_forward(m, d)
    n_move, n_hold = (int(round(s / DT)) for s in HANG_S)
    for k in range(n_move + n_hold):
        a = min(k / n_move, 1.0)
        a = 0.5 - 0.5 * np.cos(np.pi * a)
        d.ctrl[:6] = ((1 - a) * (wide - starts)).ravel()
        mujoco.mj_step(m, d)
    d.time = 0.0
    return Start(scene, m, d, starts, d.flexvert_xpos.copy())


def cloud(start: Start) -> np.ndarray:
    """What a depth sensor reports at the stage start: every towel vertex, ``(V, 3)`` m."""
    return np.asarray(start.vertices, float)


# ---- metrics (traceable) -------------------------------------------------------------


def covered_fraction(verts_v3, tris_e3, area, res=COVER_RES, box=COVER_BOX):
    """Area the towel covers seen from above, over its true area (traceable).

    Raster points every ``res`` m over ``box``; a point is covered if it lies
    inside the horizontal projection of any triangle (barycentric test).

    Args:
      verts_v3: ``(V, 3)`` vertex positions (m).
      tris_e3: ``(E, 3)`` int triangle vertex indices.
      area: the towel's true area (m^2).
      res: raster spacing (m).
      box: ``((x_min, y_min), (x_max, y_max))`` of the raster (static).

    Returns:
      Scalar covered area / ``area``.
    """
    v = jnp.asarray(verts_v3)[:, :2]
    dt = v.dtype
    (x0, y0), (x1, y1) = box
    gx = jnp.arange(x0 + 0.5 * res, x1, res, dtype=dt)
    gy = jnp.arange(y0 + 0.5 * res, y1, res, dtype=dt)
    px, py = jnp.meshgrid(gx, gy, indexing="ij")
    px, py = px.ravel(), py.ravel()

    def step(covered, tri):
        a, b, c = v[tri[0]], v[tri[1]], v[tri[2]]
        den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        ok = jnp.abs(den) > 1e-12
        safe = jnp.where(ok, den, 1.0)
        l1 = ((b[1] - c[1]) * (px - c[0]) + (c[0] - b[0]) * (py - c[1])) / safe
        l2 = ((c[1] - a[1]) * (px - c[0]) + (a[0] - c[0]) * (py - c[1])) / safe
        inside = ok & (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        return covered | inside, None

    covered, _ = jax.lax.scan(step, jnp.zeros(px.shape, bool), jnp.asarray(tris_e3))
    return jnp.sum(covered).astype(dt) * res * res / area


def fold_error(verts_v3, held_n, opposite_n):
    """Mean horizontal distance (m) between the held edge's vertices and the opposite edge's.

    Args:
      verts_v3: ``(V, 3)`` vertex positions.
      held_n, opposite_n: ``(n,)`` vertex indices of the two edges, column by column.
    """
    v = jnp.asarray(verts_v3)
    d = v[jnp.asarray(held_n), :2] - v[jnp.asarray(opposite_n), :2]
    return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1)))


_cover_jit = jax.jit(covered_fraction, static_argnames=("res", "box"))
_fold_jit = jax.jit(fold_error)


def edges(scene: Scene):
    """``(held (nx,), opposite (nx,))`` vertex indices of the held and the opposite long edge."""
    nx, ny = grid_counts(scene.size)
    ix = np.arange(nx)
    return vertex_index(ix, ny - 1, ny), vertex_index(ix, 0, ny)


def triangles(m) -> np.ndarray:
    """``(E, 3)`` triangle vertex indices of the towel flex."""
    return np.asarray(m.flex_elem[:3 * m.flex_elemnum[0]]).reshape(-1, 3)


# ---- demonstrations ----------------------------------------------------------------------


class DemoSpec(NamedTuple):
    """One demonstration's variation: grasp ``insets`` (m), pull ``force`` (N), pull ``start`` (s)."""

    insets: tuple
    force: float
    start: float


DEMO_SPECS = (
    DemoSpec((0.02, 0.02), 3.0, 0.50),
    DemoSpec((0.00, 0.03), 2.6, 0.40),
    DemoSpec((0.04, 0.01), 3.4, 0.55),
    DemoSpec((0.01, 0.00), 2.8, 0.45),
    DemoSpec((0.03, 0.04), 3.2, 0.60),
)


def _blend(a):
    a = min(max(a, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * a)


def teacher_path(t, height, look):
    """The teacher's gripper ``(x, z)`` at time ``t`` (m) for a towel of ``height`` m.

    Args:
      t: time (s).
      height: the towel height the teacher lays down and folds (the demo towel's).
      look: dict the teacher fills as it looks at the towel: ``"free_edge_5.0"``
        and ``"free_edge_5.5"``, the free edge's mean ``x`` at 5 s and 5.5 s.
    """
    x0, z0 = HANG_X, HANG_Z
    r = height - 0.02  # arc about (x0, 0.02): one towel height from the free edge at the start
    lz = 0.02 + r  # lowered: the free edge just touches the table
    if t < 2.0:
        return x0, z0
    if t < 3.0:
        a = _blend(t - 2.0)
        return x0, z0 + a * (lz - z0)
    if t < 5.0:
        ph = 0.5 * np.pi * _blend((t - 3.0) / 2.0)
        return x0 - r * np.sin(ph), 0.02 + r * np.cos(ph)
    sx, sz = x0 - r, 0.02
    ex = look.get("free_edge_5.0", x0) - 0.98 * height
    if t < 5.5:
        a = _blend((t - 5.0) / 0.5)
        return sx + a * (ex - sx), sz + a * (0.05 - sz)
    fx = look.get("free_edge_5.5", x0) + 0.01
    if t < RELEASE_S:
        ps = np.pi * _blend((t - 5.5) / 2.5)
        rr = 0.5 * (fx - ex)
        return ex + rr - rr * np.cos(ps), 0.05 - 0.03 * (t - 5.5) / 2.5 + rr * np.sin(ps)
    return fx, 0.02 + 0.10 * _blend((t - RELEASE_S) / 0.5)


def teacher_policy(spec: DemoSpec, start: Start):
    """The kinesthetic teacher: pulls the corners apart with ``spec.force``, places ``x, z``."""
    starts = start.starts
    height = float(start.scene.size[1])
    _, opposite = edges(start.scene)
    look = {}
    out = np.array([-1.0, 1.0])
    held_y = starts[:, 1].copy()  # the y the grippers keep after the release

    def policy(k, q_obs, qd_obs, m=None, d=None):
        t = k * DT
        for key, when in (("free_edge_5.0", 5.0), ("free_edge_5.5", FLAT_AT_S)):
            if key not in look and t >= when - 1e-9:
                look[key] = float(np.mean(d.flexvert_xpos[opposite, 0]))
        x, z = teacher_path(t, height, look)
        target = np.array([[x, starts[0, 1], z], [x, starts[1, 1], z]])
        force = np.zeros((2, 3))
        if spec.start <= t < RELEASE_S:
            target[:, 1] = q_obs[:, 1]  # the y servo only damps
            ramp = min((t - spec.start) / PULL_RAMP, 1.0)
            force[:, 1] = out * spec.force * ramp + (dfm.SERVO_KV - TEACHER_DAMPING) * qd_obs[:, 1]
        elif t >= RELEASE_S:
            target[:, 1] = held_y
        if t < RELEASE_S:
            held_y[:] = q_obs[:, 1]
        return target - starts, force
    return policy


def _release_events(eq_ids, n=None):
    n = int(round(RELEASE_S / DT)) if n is None else n

    def events(k, m, d):
        if k == n:
            d.eq_active[eq_ids] = 0
    return events


def episode(start: Start, policy, servo_scale=1.0, n_waypoints=N_WAYPOINTS):
    """One episode from a hung towel (the start state is copied).

    Returns:
      ``(record, vertices (W, V, 3))``: the
      :class:`~tpsn_jax.sim.deformable.Record` (probe ``"tension"`` ``(W, 2)``:
      the corner connect forces, N) and the towel's vertices every control step.
    """
    import mujoco

    m = copy.copy(start.model)
    dfm.set_servo_scale(m, servo_scale)
    d = copy.copy(start.data)
    eq = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{hd}") for hd in dfm.HANDS]

    def probe(m, d):
        return dict(tension=np.array([np.linalg.norm(dfm.equality_force(m, d, e)) for e in eq]),
                    vertices=d.flexvert_xpos.copy())
    rec = dfm.simulate(m, d, policy, n_waypoints, STEPS_PER_WAYPOINT, start.starts, probe=probe,
                       events=_release_events(eq))
    return rec, rec.probe["vertices"]


def _concat(a: dfm.Record, b: dfm.Record) -> dfm.Record:
    probe = {k: np.concatenate([a.probe[k], b.probe[k]]) for k in a.probe}
    return dfm.Record(np.concatenate([a.hand_pos, b.hand_pos]),
                      np.concatenate([a.hand_force, b.hand_force]), probe, a.finite and b.finite)


def _blend_start(q_w23, q_now_23):
    """The trajectory with its first :data:`BLEND` waypoints blended from ``q_now_23``."""
    q = np.array(q_w23, float)
    for w in range(min(BLEND, len(q))):
        a = (w + 1) / (BLEND + 1)
        q[w] = (1 - a) * q_now_23 + a * q[w]
    return q


def staged_episode(start: Start, stages, kind):
    """A test episode in the seed's two stages, each transferred from its own scene cloud.

    Stage 1 (straighten, lay down) is transferred from the hung towel; stage 2
    (fold) from the towel as stage 1 left it at 5.5 s (the seed stores "point
    cloud of the scene at the beginning of each stage").  Each stage's
    trajectory starts from where the grippers are (:data:`BLEND` waypoints).

    Args:
      start: the hung test towel (:class:`Start`).
      stages: ``(stage 1, stage 2)`` :class:`~tpsn_jax.sim.deformable.Demonstrations`
        (from :func:`split_stages`).
      kind: ``"kinematic"`` or ``"impedance"``.

    Returns:
      ``(record (W = 190), vertices (W, V, 3), (transfer 1, transfer 2))``.
    """
    import mujoco

    if kind not in ("kinematic", "impedance"):
        raise ValueError(f"kind must be 'kinematic' or 'impedance', got {kind!r}")
    m = copy.copy(start.model)
    d = copy.copy(start.data)
    dfm.set_servo_scale(m, 1.0 if kind == "kinematic" else dfm.PD_FLOOR)
    eq = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{hd}") for hd in dfm.HANDS]

    def probe(m, d):
        return dict(tension=np.array([np.linalg.norm(dfm.equality_force(m, d, e)) for e in eq]),
                    vertices=d.flexvert_xpos.copy())

    def controller(tr, q_now):
        if kind == "kinematic":
            return dfm.kinematic_controller(_blend_start(tr.baseline, q_now))
        return dfm.impedance_controller(_blend_start(tr.mean, q_now), tr.kp, tr.kv, tr.u_ff)

    dofs = dfm.hand_dofs(m)
    transfers, recs = [], []
    n_release = int(round((RELEASE_S - STAGE1 * dfm.CONTROL_DT) / DT))
    for i, (demos, n_way) in enumerate(zip(stages, (STAGE1, N_WAYPOINTS - STAGE1))):
        tr = dfm.transfer(demos, d.flexvert_xpos.copy())
        ctrl = controller(tr, d.qpos[dofs] + start.starts)
        release = _release_events(eq, n_release) if i == 1 else None
        rec = dfm.simulate(m, d, dfm.controller_policy(ctrl, start.starts, STEPS_PER_WAYPOINT),
                           n_way, STEPS_PER_WAYPOINT, start.starts, probe=probe, events=release)
        transfers.append(tr)
        recs.append(rec)
        if not rec.finite:
            break
    if len(recs) == 1:  # stage 1 blew up: stage 2 is NaN
        n2 = N_WAYPOINTS - STAGE1
        nan = lambda a: np.full((n2,) + np.shape(a)[1:], np.nan)
        recs.append(dfm.Record(nan(recs[0].hand_pos), nan(recs[0].hand_force),
                               {k: nan(v) for k, v in recs[0].probe.items()}, False))
        transfers.append(None)
    rec = _concat(*recs)
    return rec, rec.probe["vertices"], tuple(transfers)


def split_stages(demos: dfm.Demonstrations, vertices_at_stage2):
    """The seed's two stages of the recorded demonstrations.

    Args:
      demos: full-length :class:`~tpsn_jax.sim.deformable.Demonstrations`.
      vertices_at_stage2: ``(K, V, 3)`` each demo towel at the start of stage 2
        (the stage-2 scene clouds).

    Returns:
      ``(stage 1, stage 2)`` demonstrations (:data:`STAGE1` and the remaining waypoints).
    """
    def part(sl, clouds):
        return dfm.Demonstrations(demos.specs, demos.teacher[:, sl], demos.positions[:, sl],
                                  demos.forces[:, sl], np.asarray(clouds, float), {},
                                  demos.finite)
    return (part(slice(0, STAGE1), demos.clouds),
            part(slice(STAGE1, N_WAYPOINTS), vertices_at_stage2))


class Outcome(NamedTuple):
    """One episode's towel metrics.

    Attributes:
      controller: ``"kinematic"``, ``"impedance"`` (or ``"replay"`` for a demo).
      flatness: covered area / true area at :data:`FLAT_AT_S`.
      fold_error: mean held-to-opposite edge distance at the end (m).
      success: flatness >= :data:`FLAT_ENOUGH` and fold error <= :data:`FOLD_TOLERANCE`.
      finite: the simulation stayed finite.
      hand_pos: ``(W, 2, 3)`` gripper positions (m).
      edge_tension: ``(2,)`` corner forces at :data:`FLAT_AT_S` (N).
      final_cover: covered fraction at the end (a fold in half covers about 0.5).
      flat_vertices, final_vertices: ``(V, 3)`` towel vertices at :data:`FLAT_AT_S`
        and at the end (m).
    """

    controller: str
    flatness: float
    fold_error: float
    success: bool
    finite: bool
    hand_pos: np.ndarray
    edge_tension: np.ndarray
    final_cover: float
    flat_vertices: np.ndarray
    final_vertices: np.ndarray


def score(start: Start, name, rec, flat_verts, final_verts) -> Outcome:
    """Flatness (of ``flat_verts``, the towel at 5.5 s), fold-edge error and success (of
    ``final_verts``) of one episode."""
    if not rec.finite:
        return Outcome(name, float("nan"), float("nan"), False, False, rec.hand_pos,
                       np.full(2, np.nan), float("nan"), None, None)
    w, h = (float(a) for a in start.scene.size)
    tris = triangles(start.model)
    held, opposite = edges(start.scene)
    i_flat = int(round(FLAT_AT_S / dfm.CONTROL_DT))
    flat = float(_cover_jit(np.asarray(flat_verts, np.float32), tris, w * h))
    final = float(_cover_jit(np.asarray(final_verts, np.float32), tris, w * h))
    err = float(_fold_jit(final_verts, held, opposite))
    return Outcome(name, flat, err, flat >= FLAT_ENOUGH and err <= FOLD_TOLERANCE, True,
                   rec.hand_pos, rec.probe["tension"][i_flat], final, flat_verts, final_verts)


def record_demonstrations(specs=DEMO_SPECS, progress=None,
                          n_waypoints=N_WAYPOINTS) -> dfm.Demonstrations:
    """Teacher runs, then their high-gain replays on the identical hung demo towels.

    Returns:
      full-length :class:`~tpsn_jax.sim.deformable.Demonstrations`; ``probe``
      holds the replays' ``"flatness"``, ``"fold_error"`` ``(K,)`` (full-length
      runs only) and ``"stage2_vertices"`` ``(K, V, 3)``, the towels at the
      start of stage 2 (:func:`split_stages`).
    """
    teach, pos, frc, clouds, fin, flat, fold, stage2 = [], [], [], [], [], [], [], []
    for i, spec in enumerate(specs):
        start = hang(Scene(DEMO_SIZE, tuple(spec.insets)))
        t_rec, _ = episode(start, teacher_policy(spec, start), n_waypoints=n_waypoints)
        ctrl = dfm.kinematic_controller(t_rec.hand_pos)
        r_rec, verts = episode(start, dfm.controller_policy(ctrl, start.starts, STEPS_PER_WAYPOINT),
                               servo_scale=dfm.REPLAY_SCALE, n_waypoints=n_waypoints)
        teach.append(t_rec.hand_pos)
        pos.append(r_rec.hand_pos)
        frc.append(r_rec.hand_force)
        clouds.append(cloud(start))
        fin.append(t_rec.finite and r_rec.finite)
        stage2.append(verts[min(STAGE1, len(verts) - 1)])
        if n_waypoints == N_WAYPOINTS:
            o = score(start, "replay", r_rec, verts[STAGE1], verts[-1])
            flat.append(o.flatness)
            fold.append(o.fold_error)
            if progress:
                progress(f"demo {i}: replay flatness {o.flatness:.3f}, fold error "
                         f"{100 * o.fold_error:.1f} cm")
    return dfm.Demonstrations(tuple(specs), np.stack(teach), np.stack(pos), np.stack(frc),
                              np.stack(clouds), dict(flatness=np.array(flat),
                                                     fold_error=np.array(fold),
                                                     stage2_vertices=np.stack(stage2)),
                              np.array(fin))


def run_scene(demos, scene: Scene):
    """Hangs ``scene``'s towel and runs both controllers, each stage transferred from its cloud.

    Returns:
      ``(start, (stage-1 transfer, {controller: stage-2 transfer}), [kinematic Outcome,
      impedance Outcome])``.
    """
    start = hang(scene)
    stages = split_stages(demos, demos.probe["stage2_vertices"])
    outs, second = [], {}
    tr1 = None
    for name in ("kinematic", "impedance"):
        rec, verts, (tr1, tr2) = staged_episode(start, stages, name)
        second[name] = tr2
        outs.append(score(start, name, rec, verts[STAGE1], verts[-1]))
    return start, (tr1, second), outs


INSETS = ((0.02, 0.02), (0.0, 0.0), (0.04, 0.04), (0.0, 0.04), (0.04, 0.0), (0.01, 0.03),
          (0.03, 0.01))
EXPERIMENT_SCENES = {
    "full": tuple(Scene(s, i) for s in TEST_SIZES for i in INSETS),
    "quick": tuple(Scene(s, (0.02, 0.02)) for s in TEST_SIZES),
    "toy": (Scene((0.90, 0.42), (0.02, 0.02)),),
}
STRAIGHTEN = (1.0, 2.0)  # s: the corners are pulled apart, the towel still hanging
FOLDING = (5.5, RELEASE_S)
GAINS_SCENE = Scene((0.90, 0.42), (0.02, 0.02))


def _in_stage2(segment):
    t0 = STAGE1 * dfm.CONTROL_DT
    return (segment[0] - t0, segment[1] - t0)


def gain_summary(kp1_w233, kp2_w233):
    """Median learned side-to-side gain ``K_p,yy`` per gripper while straightening (stage 1
    gains) and folding (stage 2 gains, on their own reference timeline)."""
    kp1, kp2 = np.asarray(kp1_w233), np.asarray(kp2_w233)
    fold = _in_stage2(FOLDING)
    return dict(straighten_kyy=[dfm.segment_median(kp1[:, h, 1, 1], *STRAIGHTEN) for h in range(2)],
                fold_kyy=[dfm.segment_median(kp2[:, h, 1, 1], *fold) for h in range(2)],
                fold_kxx=[dfm.segment_median(kp2[:, h, 0, 0], *fold) for h in range(2)],
                fold_kzz=[dfm.segment_median(kp2[:, h, 2, 2], *fold) for h in range(2)])


# ---- the experiment ---------------------------------------------------------------------


def run_experiment(mode: str, out: str, progress=print) -> dict:
    """Records the demonstrations, runs both controllers on the mode's towels, writes the outputs.

    Args:
      mode: ``"full"`` (3 towels x 7 grasp-inset pairs), ``"quick"`` (3 towels)
        or ``"toy"`` (the 90 x 42 cm towel).
      out: output folder; ``towel.json``, ``towel.md``, ``towel_gains.png``,
        ``towel_final.png`` and ``towel_gains_scene.npz`` (the gain figure's aligned
        demonstrations and learned laws, both stages) are written there.
      progress: a callable taking status lines.

    Returns:
      The summary dict (also in ``towel.json``).
    """
    import os
    import platform
    import time

    if mode not in EXPERIMENT_SCENES:
        raise ValueError(f"mode must be one of {tuple(EXPERIMENT_SCENES)}, got {mode!r}")
    scenes = EXPERIMENT_SCENES[mode]
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    progress(f"recording {len(DEMO_SPECS)} demonstrations on the {DEMO_SIZE[0] * 100:.0f} x "
             f"{DEMO_SIZE[1] * 100:.0f} cm towel (teacher + high-gain replay, C MuJoCo)")
    demos = record_demonstrations(progress=lambda m: progress("  " + m))
    t1 = time.perf_counter()
    rows, gains, profile, finals = [], [], None, []
    for i, scene in enumerate(scenes):
        start, (tr1, tr2s), outs = run_scene(demos, scene)
        tr2 = tr2s["impedance"]
        gains.append(dict(size_m=list(scene.size), insets_m=list(scene.insets),
                          **gain_summary(tr1.kp, tr2.kp)))
        for o in outs:
            rows.append(dict(controller=o.controller, size_m=list(scene.size),
                             insets_m=list(scene.insets), reference_demo=tr1.reference,
                             flatness=o.flatness, fold_error_m=o.fold_error,
                             final_cover=o.final_cover, success=o.success, finite=o.finite,
                             reference_demo_fold=int(tr2s[o.controller].reference)
                             if tr2s[o.controller] is not None else None,
                             edge_tension_n=np.round(o.edge_tension, 3).tolist(),
                             hands_y_at_flat_m=np.round(
                                 o.hand_pos[int(round(FLAT_AT_S / dfm.CONTROL_DT)), :, 1],
                                 4).tolist()))
        if scene == GAINS_SCENE or (profile is None and i == len(scenes) - 1):
            kp = np.concatenate([tr1.kp, tr2.kp])
            uff = np.concatenate([tr1.u_ff, tr2.u_ff])
            profile = dict(size_m=list(scene.size), insets_m=list(scene.insets),
                           prior_ablation_straighten_kyy=dfm.prior_ablation(tr1, STRAIGHTEN),
                           prior_ablation_fold_kyy=dfm.prior_ablation(tr2, _in_stage2(FOLDING)),
                           diagnostics_straighten=dfm.gain_diagnostics(tr1, STRAIGHTEN),
                           diagnostics_fold=dfm.gain_diagnostics(tr2, _in_stage2(FOLDING)),
                           kp_diagonal_n_per_m=np.round(np.diagonal(kp, axis1=-2, axis2=-1),
                                                        2).tolist(),
                           feed_forward_n=np.round(uff, 3).tolist())
            profile_arrays = (kp, uff, scene)
            np.savez_compressed(os.path.join(out, "towel_gains_scene.npz"),
                                **{f"stage{i + 1}_{k}": getattr(t, k) for i, t in enumerate((tr1, tr2))
                                   for k in ("aligned_pos", "aligned_force", "kp", "kv", "u_ff",
                                             "mean", "baseline")})
        if scene.insets == INSETS[0] or mode != "full":
            finals.append((scene, outs))
        progress(f"scene {i + 1}/{len(scenes)}: {scene.size[0] * 100:.0f} x "
                 f"{scene.size[1] * 100:.0f} cm, insets {scene.insets}: " + ", ".join(
                     f"{o.controller} {'ok' if o.success else 'FAIL'} (flat {o.flatness:.2f}, "
                     f"fold {100 * o.fold_error:.1f} cm)" for o in outs))
    t2 = time.perf_counter()
    import mujoco

    summary = dict(episodes=rows,
                   demos=[dict(insets_m=list(s.insets), teacher_force_n=s.force,
                               pull_start_s=s.start,
                               replay_flatness=float(demos.probe["flatness"][k]),
                               replay_fold_error_m=float(demos.probe["fold_error"][k]),
                               finite=bool(demos.finite[k]))
                          for k, s in enumerate(demos.specs)],
                   learned=gains, gain_profile=profile,
                   meta=dict(task="towel", mode=mode, scenes=len(scenes), episodes=2 * len(scenes),
                             demo_size_m=list(DEMO_SIZE), stage_s=N_WAYPOINTS * dfm.CONTROL_DT,
                             dt_s=DT, flat_enough=FLAT_ENOUGH, fold_tolerance_m=FOLD_TOLERANCE,
                             flat_at_s=FLAT_AT_S, release_s=RELEASE_S, kp0_n_per_m=dfm.KP0,
                             kv0_ns_per_m=dfm.KV0, servo_kp_n_per_m=dfm.SERVO_KP,
                             replay_scale=dfm.REPLAY_SCALE, pd_floor=dfm.PD_FLOOR,
                             straighten_s=list(STRAIGHTEN), folding_s=list(FOLDING),
                             simulator="MuJoCo C " + mujoco.__version__,
                             demos_s=round(t1 - t0, 1), test_s=round(t2 - t1, 1),
                             machine=platform.processor() or platform.machine(),
                             cpu_count=os.cpu_count()))
    dfm.write_json(os.path.join(out, "towel.json"), summary)
    dfm.write_text(os.path.join(out, "towel.md"),
                   f"# Straightening and folding towels ({mode}: {len(scenes)} scenes x 2 "
                   f"controllers, C MuJoCo)\n\n{table_markdown(summary)}\n")
    kp, uff, gscene = profile_arrays
    dfm.plot_gains(kp, os.path.join(out, "towel_gains.png"),
                   f"Learned position gains, {gscene.size[0] * 100:.0f} x "
                   f"{gscene.size[1] * 100:.0f} cm towel (stage 1, then stage 2 from 5.5 s; "
                   f"reference timelines)",
                   segments=((*STRAIGHTEN, "straighten"), (*FOLDING, "fold")), force_w23=uff)
    plot_final(finals, os.path.join(out, "towel_final.png"))
    return summary


def table_markdown(summary: dict) -> str:
    """Per towel size: successes, flatness and fold-edge error of both controllers."""
    rows = summary["episodes"]
    sizes = []
    for r in rows:
        if r["size_m"] not in sizes:
            sizes.append(r["size_m"])
    lines = ["| towel | scenes | kinematic: success | flatness (median, min) | fold error cm "
             "(median) | impedance: success | flatness (median, min) | fold error cm (median) |",
             "|---|---|---|---|---|---|---|---|"]
    for size in sizes:
        cells = []
        for name in ("kinematic", "impedance"):
            sel = [r for r in rows if r["size_m"] == size and r["controller"] == name]
            fl = np.array([r["flatness"] for r in sel], float)
            fe = np.array([r["fold_error_m"] for r in sel], float)
            cells += [f"{sum(r['success'] for r in sel)}/{len(sel)}",
                      f"{np.nanmedian(fl):.2f} ({np.nanmin(fl):.2f})",
                      f"{100 * np.nanmedian(fe):.1f}"]
        n = len([r for r in rows if r["size_m"] == size]) // 2
        lines.append(f"| {size[0] * 100:.0f} x {size[1] * 100:.0f} cm | {n} | "
                     + " | ".join(cells) + " |")
    larger = [r for r in rows if tuple(r["size_m"]) != tuple(summary["meta"]["demo_size_m"])]
    tot = {name: (sum(r["success"] for r in larger if r["controller"] == name),
                  sum(1 for r in larger if r["controller"] == name))
           for name in ("kinematic", "impedance")}
    meta = summary["meta"]
    lines.append("")
    lines.append(f"Larger towels: kinematic {tot['kinematic'][0]}/{tot['kinematic'][1]}, impedance "
                 f"{tot['impedance'][0]}/{tot['impedance'][1]} successes (flatness >= "
                 f"{meta['flat_enough']:g} at {meta['flat_at_s']:g} s and fold-edge error <= "
                 f"{100 * meta['fold_tolerance_m']:g} cm).")
    demos = summary["demos"]
    lines.append("")
    lines.append("Demonstrations replayed on their own towel: flatness "
                 + ", ".join(f"{d['replay_flatness']:.2f}" for d in demos) + "; fold error "
                 + ", ".join(f"{100 * d['replay_fold_error_m']:.1f}" for d in demos) + " cm.")
    learned = summary["learned"]
    if learned:
        def span(key, h):
            v = np.array([g[key][h] for g in learned])
            return f"{v.min():.0f}-{v.max():.0f}" if round(v.min()) != round(v.max()) else f"{v.min():.0f}"

        lines.append("")
        lines.append("Learned side-to-side gain K_p,yy (median over the segment; range over the "
                     f"scenes), left / right gripper: straightening {span('straighten_kyy', 0)} / "
                     f"{span('straighten_kyy', 1)} N/m, folding {span('fold_kyy', 0)} / "
                     f"{span('fold_kyy', 1)} N/m (prior {meta['kp0_n_per_m']:g} N/m).")
    profile = summary.get("gain_profile") or {}
    lines += dfm.ablation_lines(profile, "prior_ablation_straighten_kyy", "straightening")
    lines += dfm.ablation_lines(profile, "prior_ablation_fold_kyy", "folding")
    lines += dfm.diagnostics_lines(profile.get("diagnostics_straighten"), "straightening")
    lines += dfm.diagnostics_lines(profile.get("diagnostics_fold"), "folding")
    return "\n".join(lines)


def plot_final(finals, path):
    """Top views of the towels laid flat (5.5 s) and folded (end), both controllers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    fig, axes = plt.subplots(2, 2 * len(finals), figsize=(2.6 * 2 * len(finals), 5.2),
                             squeeze=False)
    col = 0
    for scene, outs in finals:
        for o in outs:
            for row, (label, verts) in enumerate((("laid flat", o.flat_vertices),
                                                  ("folded", o.final_vertices))):
                ax = axes[row, col]
                if verts is not None:
                    ax.scatter(verts[:, 0], verts[:, 1], s=2, c=verts[:, 2], cmap="viridis",
                               vmin=0.0, vmax=0.1)
                ax.set_aspect("equal")
                ax.set_xlim(HANG_X - 0.6, HANG_X + 0.15)
                ax.set_ylim(-0.55, 0.55)
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(f"{scene.size[0] * 100:.0f}x{scene.size[1] * 100:.0f} {o.controller}\n"
                             f"{label}: " + (f"{o.flatness:.2f}" if row == 0
                                             else f"{100 * o.fold_error:.1f} cm"), fontsize=7)
            col += 1
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
