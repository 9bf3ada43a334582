r"""The simulated PR2 needle-insertion task (seed 000 §V-B, Fig. 3-5).

* :func:`scene_observation` — the points and normals a perception system
  would report for a scene (Fig. 4), from the scene geometry only: corners of
  the needle box at its start, of the left pad's top, of the right pad and of
  its hole; each point is the site of two or three orthogonal normals, the
  outward normals of the faces meeting there.
* :func:`demonstration` — the paper's one programmatic demo: grasp the needle
  from the side on the left pad, roll it upside down while carrying it right,
  insert it into the hole; tool-frame waypoints interpolated at the 20 Hz
  control rate (positions linear, orientations slerp).
* :func:`inverse_kinematics` — batched damped-least-squares IK with the
  Jacobian from MJX (``mjx.jac``), joint limits enforced.
* :func:`simulate` — MJX rollouts: position servos track the joint targets
  (linearly interpolated, velocity feed-forward), the grasp weld switches on
  at the grasp step; returns the final needle pose, success and margins.
* :func:`success_margins` — the success definition.

**Success** (all of): the state is finite; the needle's lowest corner is at
least ``MIN_DEPTH`` (1 cm) below the right pad's bottom face; where the needle
axis crosses the pad's mid-plane it is within the hole opening shrunk by
nothing and widened by 1 mm (``|dx|, |dy| <= clearance + 1 mm`` from the hole
centre: a needle forced through the rim of the frame is not inserted); the
axis is within 15 degrees of vertical.  The margins (depth, lateral error,
angle) are returned for every episode.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import model as scene

DT = 0.005
CONTROL_DT = 0.05
STEPS_PER_WAYPOINT = int(round(CONTROL_DT / DT))
GRASP_TIME = 0.45
MIN_DEPTH = 0.01
MAX_ANGLE_DEG = 15.0
LATERAL_TOL = scene.HOLE_CLEARANCE + 0.001
# a joint or free-body speed above this (rad/s or m/s) at any step is a penetration blow-up
MAX_SPEED = 100.0
# why an episode failed (``Outcome.reason``), checked in this order
REASONS = ("success", "diverged: non-finite state", "diverged: speed above MAX_SPEED",
           "grasp missed", "needle not through the pad", "needle off the hole axis",
           "needle tilted more than MAX_ANGLE_DEG")
GRASP_BELOW_CENTRE = 0.03  # the tool grips the needle 3 cm below its centre
# IK seed near the pre-grasp pose (from a 128-start DLS search over the joint box); from the
# home posture DLS stalls at the shoulder-pan and upper-arm-roll limits
IK_SEED = (-0.14, 1.176, -0.704, -1.798, 2.418, -0.822, 3.972)


def _box_corners(centre, half):
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return np.asarray(centre) + signs * np.asarray(half), signs


def _corner_normals(signs, axes=(0, 1, 2), flip=()):
    """For each corner, the outward face normals along ``axes`` (inward for ``flip`` axes)."""
    out = []
    for s in signs:
        nrm = []
        for a in axes:
            v = np.zeros(3)
            v[a] = -s[a] if a in flip else s[a]
            nrm.append(v)
        out.append(nrm)
    return out


def scene_observation(offset=0.0, pad_shift=(0.0, 0.0)):
    """Points and normals of a scene whose right pad is moved ``offset`` towards the robot.

    Args:
      offset: displacement of the right pad along -x (metres), 0 for the demo.
      pad_shift: an extra (dx, dy) perturbation of the right pad (metres).

    Returns:
      ``(points (28, 3), sites (84, 3), normals (84, 3), hole_centre (3,))``
      in the robot (base_footprint) frame; sites coincide with points.
    """
    points, sites, normals = [], [], []

    def add(corners, normal_lists):
        for p, nl in zip(corners, normal_lists):
            points.append(p)
            for n in nl:
                sites.append(p)
                normals.append(n)

    corners, signs = _box_corners(scene.NEEDLE_START, scene.NEEDLE_HALF)
    add(corners, _corner_normals(signs))
    lp = np.asarray(scene.LEFT_PAD_CENTRE)
    corners, signs = _box_corners(lp, scene.LEFT_PAD_HALF)
    top = signs[:, 2] > 0
    add(corners[top], _corner_normals(signs[top]))
    hole = np.asarray(scene.RIGHT_PAD_CENTRE) + [-offset + pad_shift[0], pad_shift[1], 0.0]
    corners, signs = _box_corners(hole, (scene.PAD_HALF, scene.PAD_HALF, scene.PAD_THICK_HALF))
    add(corners, _corner_normals(signs))
    corners, signs = _box_corners(hole, (scene.HOLE_HALF, scene.HOLE_HALF, scene.PAD_THICK_HALF))
    add(corners, _corner_normals(signs, flip=(0, 1)))  # hole walls face into the opening
    return np.asarray(points), np.asarray(sites), np.asarray(normals), hole


def _quat_from_matrix(r):
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return np.array([w, x, y, z])


def _matrix_from_quat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _slerp(q0, q1, s):
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


class Demonstration(NamedTuple):
    """The programmatic demonstration.

    Attributes:
      poses: ``(W, 4, 4)`` tool-frame poses at the control rate (20 Hz).
      times: ``(W,)`` seconds.
      grasp_step: physics step at which the grasp weld switches on.
      points, sites, normals: the demo scene's observation (offset 0).
    """

    poses: np.ndarray
    times: np.ndarray
    grasp_step: int
    points: np.ndarray
    sites: np.ndarray
    normals: np.ndarray


def demonstration() -> Demonstration:
    """The demo: side grasp on the left pad, roll 180 degrees while moving right, insert."""
    needle = np.asarray(scene.NEEDLE_START)
    hole = np.asarray(scene.RIGHT_PAD_CENTRE)
    grasp = needle - [0.0, 0.0, GRASP_BELOW_CENTRE]
    upright = np.eye(3)  # tool x forward (approach), fingers close along y
    flipped = np.diag([1.0, -1.0, -1.0])  # rolled 180 degrees about the approach axis
    pad_top = hole[2] + scene.PAD_THICK_HALF
    tool_in = pad_top - 0.06 + scene.NEEDLE_HALF[2] + GRASP_BELOW_CENTRE  # lower end 6 cm deep
    # after the roll the needle hangs NEEDLE_HALF + GRASP_BELOW_CENTRE below the tool point
    keys = [
        (0.0, grasp - [0.10, 0.0, 0.0], upright),
        (0.4, grasp, upright),
        (0.55, grasp, upright),
        (0.85, grasp + [0.0, 0.0, 0.14], upright),
        (1.75, np.array([hole[0], hole[1], tool_in + 0.09]), flipped),
        (2.05, np.array([hole[0], hole[1], tool_in + 0.065]), flipped),
        (2.45, np.array([hole[0], hole[1], tool_in]), flipped),
        (2.6, np.array([hole[0], hole[1], tool_in]), flipped),
    ]
    times = np.arange(0.0, keys[-1][0] + 1e-9, CONTROL_DT)
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    for i, t in enumerate(times):
        for (t0, p0, r0), (t1, p1, r1) in zip(keys, keys[1:]):
            if t0 <= t <= t1 + 1e-9:
                s = (t - t0) / (t1 - t0)
                poses[i, :3, 3] = p0 + s * (p1 - p0)
                poses[i, :3, :3] = _matrix_from_quat(_slerp(_quat_from_matrix(r0),
                                                            _quat_from_matrix(r1), s))
                break
    points, sites, normals, _ = scene_observation(0.0)
    return Demonstration(poses, times, int(round(GRASP_TIME / DT)), points, sites, normals)


# ---- MJX --------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def mjx_model():
    """``(mj_model, mjx_model)`` of the shipped scene (built once per process)."""
    from mujoco import mjx

    m = scene.load_model()
    with jax.ensure_compile_time_eval():  # concrete arrays even when first called under jit
        return m, mjx.put_model(m)


def _ids():
    import mujoco

    m, _ = mjx_model()
    return dict(tool=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool"),
                palm=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "r_gripper_palm_link"),
                needle=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "needle"))


def joint_limits():
    """``(lower (7,), upper (7,))`` with +-inf for the continuous rolls."""
    m, _ = mjx_model()
    lo = np.where(m.jnt_limited[:7], m.jnt_range[:7, 0], -np.inf)
    hi = np.where(m.jnt_limited[:7], m.jnt_range[:7, 1], np.inf)
    return lo, hi


def _rotation_error(r, r_target):
    """Small-angle rotation vector taking ``r`` to ``r_target`` (world frame)."""
    return 0.5 * (jnp.cross(r[:, 0], r_target[:, 0]) + jnp.cross(r[:, 1], r_target[:, 1])
                  + jnp.cross(r[:, 2], r_target[:, 2]))


def tool_pose_and_jacobian(q7):
    """Tool position ``(3,)``, rotation ``(3, 3)`` and ``(6, 7)`` Jacobian (MJX) at arm angles."""
    from mujoco import mjx

    m, mx = mjx_model()
    ids = _ids()
    d = mjx.make_data(m)
    d = d.replace(qpos=d.qpos.at[:7].set(q7))
    d = mjx.kinematics(mx, d)
    d = mjx.com_pos(mx, d)
    pos = d.site_xpos[ids["tool"]]
    rot = d.site_xmat[ids["tool"]].reshape(3, 3)
    jacp, jacr = mjx.jac(mx, d, pos, ids["palm"])
    return pos, rot, jnp.concatenate([jacp[:7].T, jacr[:7].T], axis=0)


def _ik_solve(q0, target, n_iter, damping=0.03, max_step=0.25, rot_weight=0.3):
    lo, hi = (jnp.asarray(a) for a in joint_limits())

    def body(_, q):
        pos, rot, jac = tool_pose_and_jacobian(q)
        err = jnp.concatenate([target[:3, 3] - pos, rot_weight * _rotation_error(rot, target[:3, :3])])
        jw = jac.at[3:].multiply(rot_weight)
        dq = jw.T @ jnp.linalg.solve(jw @ jw.T + damping ** 2 * jnp.eye(6, dtype=q.dtype), err)
        dq = jnp.clip(dq, -max_step, max_step)
        return jnp.clip(q + dq, lo, hi)

    return jax.lax.fori_loop(0, n_iter, body, q0)


def inverse_kinematics(poses_w44, q_seed=None, first_iters=150, iters=12):
    """Joint targets for a tool-pose trajectory (DLS, warm-started along the waypoints).

    Args:
      poses_w44: ``(W, 4, 4)`` tool poses.
      q_seed: ``(7,)`` start of the first solve (default ``IK_SEED``).
      first_iters, iters: DLS iterations for the first / every later waypoint.

    Returns:
      ``(q_w7, pos_err_w, rot_err_w)``: joint angles within the limits and the
      remaining position (m) and rotation (rad) errors.
    """
    poses_w44 = jnp.asarray(poses_w44)
    dt = poses_w44.dtype
    q0 = jnp.asarray(IK_SEED if q_seed is None else q_seed, dt)
    q_first = _ik_solve(q0, poses_w44[0], first_iters)

    def step(q, target):
        q = _ik_solve(q, target, iters)
        pos, rot, _ = tool_pose_and_jacobian(q)
        perr = jnp.linalg.norm(target[:3, 3] - pos)
        rerr = jnp.linalg.norm(_rotation_error(rot, target[:3, :3]))
        return q, (q, perr, rerr)

    _, (q_w, perr, rerr) = jax.lax.scan(step, q_first, poses_w44)
    return q_w, perr, rerr


class Outcome(NamedTuple):
    """Result of one episode (leading batch axes under ``vmap``).

    Attributes:
      success: bool.
      depth: m, how far the needle's lowest corner is below the pad's bottom
        face (positive = through).
      lateral: m, max(|dx|, |dy|) of the needle axis from the hole centre at
        the pad's mid-plane.
      angle: rad, needle axis to vertical.
      finite: False if the simulation diverged (NaN/inf state).
      grasped: whether the grasp weld switched on.
      needle_pos: ``(3,)`` final needle centre; needle_rot: ``(3, 3)``.
      reason: int32 index into :data:`REASONS` (0 = success), the first
        failed check in the order of ``REASONS``; :func:`failure_reason`
        turns it into text.
      peak_speed: max over the episode of the largest ``|qvel|`` entry
        (rad/s or m/s; 0 where it was non-finite).
    """

    success: jax.Array
    depth: jax.Array
    lateral: jax.Array
    angle: jax.Array
    finite: jax.Array
    grasped: jax.Array
    needle_pos: jax.Array
    needle_rot: jax.Array
    reason: jax.Array
    peak_speed: jax.Array


def classify(finite, peak_speed, grasped, depth, lateral, angle):
    """Index into :data:`REASONS` of the first failed check (0 = success); traceable."""
    checks = [~finite, ~(peak_speed <= MAX_SPEED), ~grasped, ~(depth >= MIN_DEPTH),
              ~(lateral <= LATERAL_TOL), ~(angle <= np.radians(MAX_ANGLE_DEG))]
    reason = jnp.zeros(jnp.shape(finite), jnp.int32)
    for code in range(len(checks), 0, -1):
        reason = jnp.where(checks[code - 1], jnp.int32(code), reason)
    return reason


def failure_reason(outcome) -> list[str] | str:
    """Text of ``outcome.reason``: one string, or a list for a batch of episodes."""
    codes = np.asarray(outcome.reason)
    if codes.ndim == 0:
        return REASONS[int(codes)]
    return [REASONS[int(c)] for c in codes.reshape(-1)]


def success_margins(needle_pos, needle_rot, hole_centre):
    """The success test and its continuous margins from a needle pose (see module docstring)."""
    half = jnp.asarray(scene.NEEDLE_HALF, needle_pos.dtype)
    signs = jnp.asarray([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                        needle_pos.dtype)
    corners = needle_pos + (signs * half) @ needle_rot.T
    pad_bottom = hole_centre[2] - scene.PAD_THICK_HALF
    depth = pad_bottom - jnp.min(corners[:, 2])
    axis = needle_rot[:, 2]
    axis_z = jnp.where(jnp.abs(axis[2]) > 1e-6, axis[2], 1e-6)
    at_mid = needle_pos + axis * (hole_centre[2] - needle_pos[2]) / axis_z
    lateral = jnp.max(jnp.abs(at_mid[:2] - hole_centre[:2]))
    angle = jnp.arccos(jnp.clip(jnp.abs(axis[2]), 0.0, 1.0))
    finite = jnp.all(jnp.isfinite(needle_pos)) & jnp.all(jnp.isfinite(needle_rot))
    ok = (depth >= MIN_DEPTH) & (lateral <= LATERAL_TOL) & (angle <= np.radians(MAX_ANGLE_DEG))
    return ok & finite, depth, lateral, angle, finite


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _quat_conj(q):
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], q.dtype)


def simulate(q_w7, hole_offset, grasp_step):
    """One MJX episode: track joint waypoints, weld the needle at ``grasp_step``.

    Args:
      q_w7: ``(W, 7)`` joint targets at the 20 Hz control rate (the episode
        lasts ``W * 10`` physics steps of 5 ms).
      hole_offset: ``(3,)`` displacement of the right pad from its demo pose.
      grasp_step: physics step of the grasp (static int).

    Returns:
      :class:`Outcome`.
    """
    from mujoco import mjx

    m, mx = mjx_model()
    ids = _ids()
    n_way = q_w7.shape[0]
    dt = q_w7.dtype
    kp = jnp.asarray([g[0] for g in scene.JOINT_GAINS.values()], dt)
    kv = jnp.asarray([g[1] for g in scene.JOINT_GAINS.values()], dt)
    qd_w7 = jnp.concatenate([jnp.diff(q_w7, axis=0), jnp.zeros((1, 7), dt)]) / CONTROL_DT
    hole = jnp.asarray(scene.RIGHT_PAD_CENTRE, dt) + hole_offset

    d0 = mjx.make_data(m)
    qpos0 = jnp.asarray(m.qpos0, dt).at[:7].set(q_w7[0])
    d0 = d0.replace(qpos=qpos0, mocap_pos=d0.mocap_pos.at[0].set(hole))
    eq0 = jnp.asarray(m.eq_data, dt)

    def step(carry, k):
        d, eq_data, grasped, peak = carry
        w = jnp.minimum(k // STEPS_PER_WAYPOINT, n_way - 1)
        frac = (k % STEPS_PER_WAYPOINT) / STEPS_PER_WAYPOINT
        nxt = jnp.minimum(w + 1, n_way - 1)
        q_ref = q_w7[w] + frac * (q_w7[nxt] - q_w7[w])
        ctrl = q_ref + (kv / kp) * qd_w7[w]
        d = d.replace(ctrl=ctrl)

        def do_grasp(args):
            d, eq_data, _ = args
            p_palm, q_palm = d.xpos[ids["palm"]], d.xquat[ids["palm"]]
            p_nd, q_nd = d.xpos[ids["needle"]], d.xquat[ids["needle"]]
            r_palm = d.xmat[ids["palm"]]
            relpos = r_palm.T @ (p_nd - p_palm)
            relquat = _quat_mul(_quat_conj(q_palm), q_nd)
            tool = d.site_xpos[ids["tool"]]
            between = jnp.linalg.norm((p_nd - tool)[:2]) < 0.02
            eq_new = eq_data.at[0, 3:6].set(relpos).at[0, 6:10].set(relquat)
            return (d.replace(eq_active=d.eq_active.at[0].set(between)),
                    jnp.where(between, eq_new, eq_data), between)

        d, eq_data, grasped = jax.lax.cond(k == grasp_step, do_grasp, lambda a: a,
                                           (d, eq_data, grasped))
        d = mjx.step(mx.replace(eq_data=eq_data), d)
        speed = jnp.max(jnp.abs(d.qvel))
        peak = jnp.maximum(peak, jnp.where(jnp.isfinite(speed), speed, jnp.inf))
        return (d, eq_data, grasped, peak), None

    (d, _, grasped, peak), _ = jax.lax.scan(
        step, (d0, eq0, jnp.asarray(False), jnp.zeros((), dt)),
        jnp.arange(n_way * STEPS_PER_WAYPOINT))
    pos = d.xpos[ids["needle"]]
    rot = d.xmat[ids["needle"]].reshape(3, 3)
    ok, depth, lateral, angle, finite = success_margins(pos, rot, hole)
    finite = finite & jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
    reason = classify(finite, peak, grasped, depth, lateral, angle)
    safe = lambda a: jnp.where(jnp.isfinite(a), a, jnp.zeros_like(a))
    return Outcome(reason == 0, safe(depth), safe(lateral), safe(angle), finite, grasped,
                   safe(pos), safe(rot), reason, safe(peak))


def execute(poses_bw44, hole_offsets_b3, grasp_step):
    """IK then physics for a batch of warped tool trajectories (traceable; vmap inside).

    Returns:
      ``(outcome, q_bw7, ik_pos_err_bw)``.
    """
    def one(poses, offset):
        q_w, perr, _ = inverse_kinematics(poses)
        return simulate(q_w, offset, grasp_step), q_w, perr

    return jax.vmap(one)(poses_bw44, hole_offsets_b3)


execute_jit = jax.jit(execute, static_argnames=("grasp_step",))
