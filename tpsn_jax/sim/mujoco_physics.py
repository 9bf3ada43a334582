"""Insertion episodes in MuJoCo's threaded C simulator (``mujoco.rollout``): the CPU backend.

The same scene file, controller and success check as the MJX rollouts of
:func:`tpsn_jax.sim.insertion.simulate`, run open loop in C:

* the position-servo targets (joint waypoints linearly interpolated at the
  physics rate, velocity feed-forward ``q* + (kv / kp) qd*``) and the right
  pad's ``mocap_pos`` are the control vector of every step;
* an episode is two rollouts: up to the grasp step, then the rest with the
  grasp weld switched on (``eq_active`` in the control vector) and its
  relative pose written into a per-episode copy of the model's ``eq_data``
  (captured, as in MJX, from the palm and needle poses at the grasp step, and
  only if the needle lies between the fingers);
* the peak joint / free-body speed over every step, the final needle pose,
  the margins and the failure reason come from the returned states with the
  functions of :mod:`tpsn_jax.sim.insertion`; an episode that MuJoCo reset
  after a blow-up of the accelerations (its time jumps back) is non-finite,
  as the same blow-up is in MJX.

With ``task.compliance`` (:class:`tpsn_jax.sim.insertion.Compliance`, C
MuJoCo only) or a ``push_b3``, an episode is three rollouts: the final descent
runs on per-episode model copies with the compliant gains, the tool-target
frame and the feed-forward torques in the control vector.

Differences from MJX (measured in ``benchmarks/RESULTS.md``): C and MJX
collision code produce slightly different box-box contacts, the grasp pose is
read after the grasp step's kinematics rather than before, and the solver's
warm start restarts at the grasp.
"""

from __future__ import annotations

import copy
import functools
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import insertion
from tpsn_jax.sim import model as scene


def cpu_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def servo_controls(q_bw7):
    """``(B, W * STEPS_PER_WAYPOINT, 7)`` servo targets of every physics step (numpy).

    Joint waypoints linearly interpolated, plus the velocity feed-forward
    ``(kv / kp) qd*`` with ``qd*`` the waypoint difference over the control
    period (0 after the last waypoint), exactly as the MJX rollout.
    """
    q = np.asarray(q_bw7, float)
    b, w, _ = q.shape
    spw = insertion.STEPS_PER_WAYPOINT
    kp = np.array([g[0] for g in scene.JOINT_GAINS.values()])
    kv = np.array([g[1] for g in scene.JOINT_GAINS.values()])
    qd = np.concatenate([np.diff(q, axis=1), np.zeros((b, 1, 7))], axis=1) / insertion.CONTROL_DT
    k = np.arange(w * spw)
    way = np.minimum(k // spw, w - 1)
    nxt = np.minimum(way + 1, w - 1)
    frac = ((k % spw) / spw)[None, :, None]
    ref = q[:, way] + frac * (q[:, nxt] - q[:, way])
    return ref + (kv / kp) * qd[:, way]


def _quat_to_mat(q):
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                    axis=-1).reshape(q.shape[:-1] + (3, 3))


def _grasp_poses(m, ids, states_b):
    """Weld relative pose and the 'between the fingers' test from states at the grasp."""
    import mujoco

    d = mujoco.MjData(m)
    nq = m.nq
    relpos, relquat, between = [], [], []
    for st in states_b:
        d.qpos[:] = st[1:1 + nq]
        mujoco.mj_kinematics(m, d)
        p_palm, q_palm = d.xpos[ids["palm"]].copy(), d.xquat[ids["palm"]].copy()
        p_nd, q_nd = d.xpos[ids["needle"]].copy(), d.xquat[ids["needle"]].copy()
        r_palm = d.xmat[ids["palm"]].reshape(3, 3)
        rel_q = np.zeros(4)
        conj = q_palm * [1.0, -1.0, -1.0, -1.0]
        mujoco.mju_mulQuat(rel_q, conj, q_nd)
        relpos.append(r_palm.T @ (p_nd - p_palm))
        relquat.append(rel_q)
        tool = d.site_xpos[ids["tool"]]
        between.append(bool(np.linalg.norm((p_nd - tool)[:2]) < 0.02)
                       and bool(np.all(np.isfinite(st))))
    return np.asarray(relpos), np.asarray(relquat), np.asarray(between)


def _rollout_chunks(m, ids, datas, spec, q_bw7, holes, ctrl_all, grasp_step, chunk, finals,
                    peaks, grasped):
    from mujoco import rollout

    b = q_bw7.shape[0]
    n_steps = ctrl_all.shape[1]
    nq, nv = m.nq, m.nv
    for lo in range(0, b, chunk):
        sl = slice(lo, min(lo + chunk, b))
        nb = sl.stop - sl.start
        init = np.zeros((nb, 1 + nq + nv))
        init[:, 1:1 + nq] = m.qpos0
        init[:, 1:8] = q_bw7[sl, 0]
        mocap = np.repeat(holes[sl][:, None, :], n_steps, axis=1)
        ctrl_a = np.concatenate([ctrl_all[sl, :grasp_step], np.zeros((nb, grasp_step, 1)),
                                 mocap[:, :grasp_step]], axis=2)
        states_a, _ = rollout.rollout(m, datas, init, ctrl_a, control_spec=spec)
        at_grasp = states_a[:, -1]
        relpos, relquat, between = _grasp_poses(m, ids, at_grasp)
        models = []
        for i in range(nb):
            mi = copy.copy(m)
            if between[i]:
                mi.eq_data[0, 3:6] = relpos[i]
                mi.eq_data[0, 6:10] = relquat[i]
            models.append(mi)
        rest = n_steps - grasp_step
        ctrl_b = np.concatenate([ctrl_all[sl, grasp_step:],
                                 np.repeat(between[:, None, None].astype(float), rest, axis=1),
                                 mocap[:, grasp_step:]], axis=2)
        states_b, _ = rollout.rollout(models, datas, at_grasp, ctrl_b, control_spec=spec)
        qvel = np.concatenate([states_a[:, :, 1 + nq:], states_b[:, :, 1 + nq:]], axis=1)
        speed = np.abs(qvel).max(axis=2)
        speed = np.where(np.isfinite(speed), speed, np.inf)
        # MuJoCo resets the data (time back to 0) when the accelerations blow up: MJX
        # would carry NaN on instead, so a reset episode is a non-finite one
        times = np.concatenate([states_a[:, :, 0], states_b[:, :, 0]], axis=1)
        reset = np.any(np.diff(times, axis=1) <= 0.0, axis=1) | ~np.isfinite(times).all(axis=1)
        # MuJoCo zeroes non-finite controls where MJX propagates them: non-finite as well
        reset |= ~np.isfinite(ctrl_all[sl]).all(axis=(1, 2))
        final = states_b[:, -1].copy()
        final[reset] = np.nan
        peaks.append(np.where(reset, np.inf, speed.max(axis=1)))
        finals.append(final)
        grasped.append(between)


def _tool_targets(m, q_bw7, first_way=0):
    """Tool-site poses the joint waypoints command: ``(B, W, 3)`` positions, ``(B, W, 4)`` quats.

    Waypoints before ``first_way`` are left zero (not needed).
    """
    import mujoco

    b, w, _ = q_bw7.shape
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    pos, quat = np.zeros((b, w, 3)), np.zeros((b, w, 4))
    for i in range(b):
        for k in range(first_way, w):
            d.qpos[:7] = q_bw7[i, k]
            mujoco.mj_kinematics(m, d)
            pos[i, k] = d.site_xpos[site]
            mujoco.mju_mat2Quat(quat[i, k], d.site_xmat[site])
            if k > first_way and np.dot(quat[i, k], quat[i, k - 1]) < 0:  # one hemisphere
                quat[i, k] *= -1
    return pos, quat


def _inertia_feed_forward(m, q_bw7, first_step, n_steps):
    """``(B, S, nv)`` joint torques of the joint targets' motion (N m): passive damping + inertia.

    ``D qd*`` (the joints' passive damping at the target velocity) plus
    ``M(q_w) (qd_w - qd_{w-1}) / CONTROL_DT``: the joint targets are piecewise linear, so
    their acceleration is a velocity jump at each waypoint ``w``, whose rigid-body torque (the
    arm's mass matrix at the waypoint, armature included, no Coriolis terms) is spread over
    the physics steps centred on the waypoint.  Gravity needs none (the arm's bodies are
    gravity-compensated).
    """
    import mujoco

    b, w, _ = q_bw7.shape
    spw = insertion.STEPS_PER_WAYPOINT
    qd = np.concatenate([np.diff(q_bw7, axis=1), np.zeros((b, 1, 7))], axis=1)
    qd /= insertion.CONTROL_DT
    jump = np.diff(qd, axis=1, prepend=qd[:, :1]) / insertion.CONTROL_DT  # (B, W, 7)
    out = np.zeros((b, n_steps - first_step, m.nv))
    way = np.minimum(np.arange(first_step, n_steps) // spw, w - 1)
    out[..., :7] = m.dof_damping[:7] * qd[:, way]
    d = mujoco.MjData(m)
    full = np.zeros((m.nv, m.nv))
    for k in range(max(1, first_step // spw), w):
        lo, hi = max(k * spw - spw // 2, first_step), min(k * spw + spw - spw // 2, n_steps)
        if lo >= hi:
            continue
        for i in range(b):
            d.qpos[:7] = q_bw7[i, k]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_crb(m, d)
            mujoco.mj_fullM(m, d, full)
            out[i, lo - first_step:hi - first_step, :7] += full[:7, :7] @ jump[i, k]
    return out


def _cartesian_phase(m, q_bw7, first_step, n_steps, compliance):
    """Site-actuator controls, target frames and feed-forward of steps ``first_step..n_steps-1``.

    Returns ``(ctrl (B, S, 6), target_pos (B, S, 3), target_quat (B, S, 4), qfrc (B, S, nv))``:
    the waypoints' tool poses interpolated per step as the joint targets are (linear;
    normalised linear for the quaternions), the control ``(kv / kp) v*`` feeding the target's
    linear velocity (in the target frame) forward (rotations get no velocity feed-forward),
    and the joint targets' inertial torque (:func:`_inertia_feed_forward`).
    """
    b, w, _ = q_bw7.shape
    spw = insertion.STEPS_PER_WAYPOINT
    pos_w, quat_w = _tool_targets(m, q_bw7, first_step // spw)
    k = np.arange(first_step, n_steps)
    way = np.minimum(k // spw, w - 1)
    nxt = np.minimum(way + 1, w - 1)
    frac = ((k % spw) / spw)[None, :, None]
    pos = pos_w[:, way] + frac * (pos_w[:, nxt] - pos_w[:, way])
    quat = quat_w[:, way] + frac * (quat_w[:, nxt] - quat_w[:, way])
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    vel_w = np.concatenate([np.diff(pos_w, axis=1), np.zeros((b, 1, 3))], axis=1)
    vel_w /= insertion.CONTROL_DT
    rot = _quat_to_mat(quat)  # (B, S, 3, 3)
    vel = np.einsum("bsji,bsj->bsi", rot, vel_w[:, way])  # world -> target frame
    kp, kv = compliance.gains()
    ctrl = np.zeros((b, len(k), 6))
    ctrl[..., :3] = (kv[:3] / kp[:3]) * vel
    return ctrl, pos, quat, _inertia_feed_forward(m, q_bw7, first_step, n_steps)


def _compliant_models(models, compliance, n_servo=7):
    """Copies of per-episode models with the final descent's gains (joint servos scaled)."""
    kp, kv = compliance.gains()
    out = []
    for mi in models:
        mc = copy.copy(mi)
        mc.actuator_gainprm[:n_servo, 0] *= compliance.joint_scale
        mc.actuator_biasprm[:n_servo, 1:3] *= compliance.joint_scale
        mc.actuator_gainprm[n_servo:n_servo + 6, 0] = kp
        mc.actuator_biasprm[n_servo:n_servo + 6, 1] = -kp
        mc.actuator_biasprm[n_servo:n_servo + 6, 2] = -kv
        out.append(mc)
    return out


def _rollout_phases(m, ids, datas, q_bw7, holes, ctrl_all, grasp_step, switch_step, task, push,
                    chunk, finals, peaks, grasped, keep):
    """Episodes in three rollouts: to the grasp, to ``switch_step``, then the final descent.

    The final descent runs with the compliant gains when ``task.compliance`` is set, and with
    ``push`` (``(B, 3)`` world force on the needle, N, or None) applied throughout it.
    """
    import mujoco
    from mujoco import rollout

    b = q_bw7.shape[0]
    n_steps = ctrl_all.shape[1]
    nq, nv = m.nq, m.nv
    n_servo = len(scene.JOINT_GAINS)
    n_cart = m.nu - n_servo  # 6 site actuators in the compliant model, else 0
    n_mocap = m.nmocap
    st = mujoco.mjtState
    spec = st.mjSTATE_CTRL | st.mjSTATE_EQ_ACTIVE | st.mjSTATE_MOCAP_POS | st.mjSTATE_MOCAP_QUAT
    spec_c = spec | (st.mjSTATE_XFRC_APPLIED if push is not None else 0)
    if task.compliance is not None:
        spec_c |= st.mjSTATE_QFRC_APPLIED
    needle = ids["needle"]
    for lo in range(0, b, chunk):
        sl = slice(lo, min(lo + chunk, b))
        nb = sl.stop - sl.start
        init = np.zeros((nb, 1 + nq + nv))
        init[:, 1:1 + nq] = m.qpos0
        init[:, 1:8] = q_bw7[sl, 0]

        def controls(a, z, eq_on, cart=None, target=None, xfrc=None, qfrc=None):
            n = z - a
            parts = [ctrl_all[sl, a:z], np.zeros((nb, n, n_cart)) if cart is None else cart]
            if qfrc is not None:
                parts.append(qfrc)
            if xfrc is not None:
                parts.append(xfrc)
            parts.append(np.repeat(np.asarray(eq_on, float).reshape(-1, 1, 1), n, axis=1)
                         * np.ones((nb, n, 1)))
            mpos = np.zeros((nb, n, 3 * n_mocap))
            mpos[..., :3] = holes[sl][:, None, :]
            mquat = np.zeros((nb, n, 4 * n_mocap))
            mquat[..., 0::4] = 1.0
            if target is not None:
                mpos[..., 3:6], mquat[..., 4:8] = target
            parts += [mpos, mquat]
            return np.concatenate(parts, axis=2)

        states_a, _ = rollout.rollout(m, datas, init, controls(0, grasp_step, 0.0),
                                      control_spec=spec)
        relpos, relquat, between = _grasp_poses(m, ids, states_a[:, -1])
        models = []
        for i in range(nb):
            mi = copy.copy(m)
            if between[i]:
                mi.eq_data[0, 3:6] = relpos[i]
                mi.eq_data[0, 6:10] = relquat[i]
            models.append(mi)
        states_b, _ = rollout.rollout(models, datas, states_a[:, -1],
                                      controls(grasp_step, switch_step, between),
                                      control_spec=spec)
        cart = target = qfrc = None
        if task.compliance is not None:
            cart, tpos, tquat, qfrc = _cartesian_phase(m, q_bw7[sl], switch_step, n_steps,
                                                       task.compliance)
            target = (tpos, tquat)
            models = _compliant_models(models, task.compliance, n_servo)
        xfrc = None
        if push is not None:
            xfrc = np.zeros((nb, n_steps - switch_step, m.nbody, 6))
            xfrc[:, :, needle, :3] = push[sl][:, None, :]
            xfrc = xfrc.reshape(nb, n_steps - switch_step, -1)
        states_c, _ = rollout.rollout(models, datas, states_b[:, -1],
                                      controls(switch_step, n_steps, between, cart, target,
                                               xfrc, qfrc),
                                      control_spec=spec_c)
        states = np.concatenate([states_a, states_b, states_c], axis=1)
        speed = np.abs(states[:, :, 1 + nq:]).max(axis=2)
        speed = np.where(np.isfinite(speed), speed, np.inf)
        times = states[:, :, 0]
        reset = np.any(np.diff(times, axis=1) <= 0.0, axis=1) | ~np.isfinite(times).all(axis=1)
        reset |= ~np.isfinite(ctrl_all[sl]).all(axis=(1, 2))
        final = states[:, -1].copy()
        final[reset] = np.nan
        peaks.append(np.where(reset, np.inf, speed.max(axis=1)))
        finals.append(final)
        grasped.append(between)
        if keep is not None:
            keep.append(states[:, :, 1:1 + nq])


@functools.lru_cache(maxsize=8)
def _outcome_fn(task: insertion.Task):
    """Success margins and failure reason of a batch of final needle poses (one program)."""

    def outcome(pos, rot, holes, peak, grasp_ok, states_finite):
        margins = jax.vmap(lambda p, r, h: insertion.success_margins(p, r, h, task))(
            pos, rot, holes)
        _, depth, top_depth, lateral, angle, yaw, finite = margins
        finite = finite & states_finite
        reason = insertion.classify(finite, peak, grasp_ok, depth, top_depth, lateral, angle,
                                    task)
        return depth, lateral, angle, yaw, finite, reason

    return jax.jit(outcome)


def simulate_batch(m, q_bw7, hole_offsets_b3, grasp_step: int,
                   task: insertion.Task = insertion.DEFAULT_TASK, nthread: Optional[int] = None,
                   chunk: int = 256, push_b3=None) -> insertion.Outcome:
    """C MuJoCo episodes for a batch of joint trajectories (numpy in, numpy out).

    Args:
      m: the task's ``mujoco.MjModel`` (``insertion.build_model(task).mj``; not modified).
      q_bw7: ``(B, W, 7)`` joint targets at the 20 Hz control rate.
      hole_offsets_b3: ``(B, 3)`` displacements of the right pad (m).
      grasp_step: physics step of the grasp.
      task: the task variant (needle size, clearance, compliance).  With
        ``task.compliance`` the final descent (from its ``start_time``) runs
        with the Cartesian impedance of
        :class:`~tpsn_jax.sim.insertion.Compliance`; ``m`` must then be the
        compliant model (``build_model(task).mj``).
      nthread: simulation threads (default: every CPU core).
      chunk: episodes per ``mujoco.rollout`` call (bounds memory).
      push_b3: optional ``(B, 3)`` constant world force on the needle (N)
        during the final descent (a test of the controller's compliance).

    Returns:
      :class:`~tpsn_jax.sim.insertion.Outcome` with leading axis B (numpy).
    """
    return simulate_batch_states(m, q_bw7, hole_offsets_b3, grasp_step, task, nthread, chunk,
                                 push_b3, keep_states=False)[0]


def simulate_batch_states(m, q_bw7, hole_offsets_b3, grasp_step: int,
                          task: insertion.Task = insertion.DEFAULT_TASK,
                          nthread: Optional[int] = None, chunk: int = 256, push_b3=None,
                          keep_states: bool = True):
    """:func:`simulate_batch` that also returns ``qpos`` after every step, ``(B, S, nq)``.

    ``S`` is ``W * STEPS_PER_WAYPOINT``; the second item is None unless ``keep_states``.
    """
    import mujoco

    n_servo = len(scene.JOINT_GAINS)
    if task.compliance is not None and m.nu != n_servo + 6:
        raise ValueError("task.compliance needs the compliant model (insertion.build_model(task)"
                         f".mj, {n_servo + 6} actuators), got one with {m.nu}")
    ids = insertion._ids(m)
    q_bw7 = np.asarray(q_bw7, float)
    offsets = np.asarray(hole_offsets_b3, float)
    b = q_bw7.shape[0]
    nthread = nthread or cpu_cores()
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    spec = (mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_EQ_ACTIVE
            | mujoco.mjtState.mjSTATE_MOCAP_POS)
    ctrl_all = servo_controls(q_bw7)
    n_steps = ctrl_all.shape[1]
    if not 0 < grasp_step < n_steps:
        raise ValueError(f"grasp_step must be in (0, {n_steps}), got {grasp_step}")
    holes = np.asarray(scene.RIGHT_PAD_CENTRE, float) + offsets
    finals, peaks, grasped = [], [], []
    # blow-ups are detected from the states: keep MuJoCo's instability warnings off stdout
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: None)
    try:
        keep = [] if keep_states else None
        if task.compliance is None and push_b3 is None and not keep_states:
            _rollout_chunks(m, ids, datas, spec, q_bw7, holes, ctrl_all, grasp_step, chunk,
                            finals, peaks, grasped)
        else:
            start = (task.compliance or insertion.Compliance()).start_time
            switch = int(round(start / insertion.DT))
            if not grasp_step < switch < n_steps:
                raise ValueError(f"the final descent's start step {switch} must lie between the "
                                 f"grasp step {grasp_step} and the episode's end {n_steps}")
            push = None if push_b3 is None else np.broadcast_to(
                np.asarray(push_b3, float), (b, 3))
            _rollout_phases(m, ids, datas, q_bw7, holes, ctrl_all, grasp_step, switch, task, push,
                            chunk, finals, peaks, grasped, keep)
    finally:
        mujoco.set_mju_user_warning(previous)
    final = np.concatenate(finals)
    peak = np.concatenate(peaks)
    grasp_ok = np.concatenate(grasped)
    pos = final[:, 1 + 7:1 + 10]
    rot = _quat_to_mat(final[:, 1 + 10:1 + 14])
    # padded to a power of two, so a grid's batches share a few compiled programs
    size = max(8, 1 << (b - 1).bit_length())
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], size - b, axis=0)]) if size > b else a
    args = (pos, rot, holes, peak, grasp_ok, np.all(np.isfinite(final), axis=1))
    with jax.default_device(jax.devices("cpu")[0]):
        outs = _outcome_fn(task)(*(jnp.asarray(pad(a)) for a in args))
    depth, lateral, angle, yaw, finite, reason = (np.asarray(a)[:b] for a in outs)
    safe = lambda a: np.where(np.isfinite(a), a, np.zeros_like(a))
    outcome = insertion.Outcome(reason == 0, safe(depth), safe(lateral), safe(angle), finite,
                                grasp_ok, safe(pos), safe(rot), reason, safe(peak), safe(yaw))
    return outcome, (np.concatenate(keep) if keep_states else None)
