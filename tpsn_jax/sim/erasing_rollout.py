"""MJX rollouts of the erasing scene and the erasing metrics (normal force, marks erased).

* :func:`rollout` — one MJX episode of either controller
  (:mod:`tpsn_jax.sim.erasing_control`), batched with ``vmap`` over episodes
  (grasp height, board height, controller) and, if wanted, over the model's
  fields; :func:`rollout_program` is that batch compiled for one model.
* :func:`erasing_metrics` — the eraser-board normal force every physics step
  (sum of the contact normal forces from the constraint solver) and the
  fraction of the marks erased: a mark is erased once the eraser's footprint
  covers it while the normal force exceeds :data:`FORCE_THRESHOLD`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import erasing_scene as scene
from tpsn_jax.sim import insertion
from tpsn_jax.sim import model as arm
from tpsn_jax.sim.erasing_control import Controller

FORCE_THRESHOLD = 3.0  # N: normal force above which the eraser erases


class Rollout(NamedTuple):
    """What one episode records.

    Attributes:
      force: ``(S,)`` eraser-board normal force every physics step (N).
      eraser_pos: ``(S, 3)``; eraser_rot: ``(S, 3, 3)`` eraser pose every physics step.
      tool_pose: ``(W, 4, 4)`` observed tool poses at the start of every control step.
      wrench: ``(W, 6)`` end-effector force (N) and torque (N m) from the joint torques,
        ``(J J^T)^{-1} J tau``, at the start of every control step.
      qpos: ``(W, 7)`` observed joints at the start of every control step.
      finite: whether the state stayed finite.
    """

    force: jax.Array
    eraser_pos: jax.Array
    eraser_rot: jax.Array
    tool_pose: jax.Array
    wrench: jax.Array
    qpos: jax.Array
    finite: jax.Array


def _contact_normal_force(d):
    """Sum of the normal forces of all active contacts (pyramidal cones, condim 3)."""
    con = d._impl.contact
    addr = con.efc_address
    rows = jnp.clip(addr, 0, None)[:, None] + jnp.arange(4)[None, :]
    normal = jnp.sum(d._impl.efc_force[rows], axis=1)
    return jnp.sum(jnp.where(addr >= 0, normal, 0.0))


def rollout(mx, ctrl: Controller, grasp_height, board_offset):
    """One MJX episode of the erasing scene (traceable; ``vmap`` it over episodes).

    Both controllers run through the same step: position servos with scaled
    default gains (``ctrl.servo_scale``; the servo's damping is integrated
    implicitly) plus an explicit joint torque in ``qfrc_applied``.

    Args:
      mx: the scene's ``mjx.Model`` (``erasing_scene.build_model().mjx``); any
        of its array fields may be batched by ``vmap``.
      ctrl: :class:`Controller` (``W`` control steps of ``STEPS_PER_WAYPOINT``
        physics steps of ``DT`` s).
      grasp_height: how much higher than in the demos the eraser sits in the
        gripper (m).
      board_offset: ``(3,)`` displacement of the board from the demo scene (m).

    Returns:
      :class:`Rollout`.
    """
    from mujoco import mjx

    ids = scene.ids(mx)
    d0 = mjx.make_data(mx)
    dt = ctrl.q_ref.dtype
    n_way = ctrl.q_ref.shape[0]
    kp = jnp.asarray([g[0] for g in arm.JOINT_GAINS.values()], dt)
    kv = jnp.asarray([g[1] for g in arm.JOINT_GAINS.values()], dt)
    scale = jnp.asarray(ctrl.servo_scale, dt)
    gain = jnp.asarray(mx.actuator_gainprm).at[:, 0].set(kp * scale)
    bias = jnp.asarray(mx.actuator_biasprm).at[:, 1].set(-kp * scale).at[:, 2].set(-kv * scale)
    eraser_pos = jnp.asarray(mx.body_pos).at[ids["eraser"], 0].add(-grasp_height)
    mx = mx.replace(actuator_gainprm=gain.astype(mx.actuator_gainprm.dtype),
                    actuator_biasprm=bias.astype(mx.actuator_biasprm.dtype),
                    body_pos=eraser_pos.astype(mx.body_pos.dtype))
    qd_ref = (jnp.concatenate([jnp.diff(ctrl.q_ref, axis=0), jnp.zeros((1, 7), dt)])
              / scene.CONTROL_DT)
    board = jnp.asarray(scene.BOARD_CENTRE, dt) + board_offset
    d0 = d0.replace(qpos=ctrl.q_ref[0].astype(d0.qpos.dtype),
                    mocap_pos=d0.mocap_pos.at[0].set(board))

    def step(d, k):
        w = k // scene.STEPS_PER_WAYPOINT
        frac = (k % scene.STEPS_PER_WAYPOINT) / scene.STEPS_PER_WAYPOINT
        nxt = jnp.minimum(w + 1, n_way - 1)
        q_des = ctrl.q_ref[w] + frac * (ctrl.q_ref[nxt] - ctrl.q_ref[w])
        qd_des = qd_ref[w]
        tau = (ctrl.kp_joint[w] @ (q_des - d.qpos) + ctrl.kv_joint[w] @ (qd_des - d.qvel)
               + ctrl.tau_ff[w])
        q_obs = d.qpos
        d = mjx.step(mx, d.replace(ctrl=q_des + (kv / kp) * qd_des, qfrc_applied=tau))
        # what the robot reads: the forward pass of the state it stepped from
        pos, rot = d.site_xpos[ids["tool"]], d.site_xmat[ids["tool"]].reshape(3, 3)
        jacp, jacr = mjx.jac(mx, d, pos, ids["palm"])
        jac = jnp.concatenate([jacp.T, jacr.T], axis=0)
        tau_all = d.actuator_force + d.qfrc_applied
        lam = jnp.asarray(1e-6, dt)
        wrench = jnp.linalg.solve(jac @ jac.T + lam * jnp.eye(6, dtype=dt), jac @ tau_all)
        pose = jnp.eye(4, dtype=dt).at[:3, :3].set(rot).at[:3, 3].set(pos)
        return d, (_contact_normal_force(d), d.xpos[ids["eraser"]],
                   d.xmat[ids["eraser"]].reshape(3, 3), pose, wrench, q_obs)

    d, (force, epos, erot, pose, wrench, qpos) = jax.lax.scan(
        step, d0, jnp.arange(n_way * scene.STEPS_PER_WAYPOINT))
    every = lambda a: a[::scene.STEPS_PER_WAYPOINT]  # the start of every control step
    pose, wrench, qpos = every(pose), every(wrench), every(qpos)
    finite = (jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(force))
              & jnp.all(jnp.isfinite(wrench)))
    safe = lambda a: jnp.where(jnp.isfinite(a), a, jnp.zeros_like(a))
    return Rollout(safe(force), safe(epos), safe(erot), safe(pose), safe(wrench), safe(qpos),
                   finite)


def erasing_metrics(force_s, eraser_pos_s3, eraser_rot_s33, marks_m3,
                    threshold=FORCE_THRESHOLD):
    """Erased fraction of the marks over time (traceable).

    A mark is erased from the first physics step at which the normal force
    exceeds ``threshold`` and the mark lies inside the eraser's face (its
    6 x 12 cm footprint, in the eraser's frame).

    Args:
      force_s: ``(S,)`` normal force (N).
      eraser_pos_s3, eraser_rot_s33: eraser centre and rotation every step.
      marks_m3: ``(M, 3)`` mark positions (m).
      threshold: force threshold (N).

    Returns:
      ``(erased_fraction_s (S,), erased_m (M,) bool)``.
    """
    local = jnp.einsum("sji,smj->smi", eraser_rot_s33, marks_m3[None] - eraser_pos_s3[:, None])
    half = jnp.asarray(scene.ERASER_HALF, force_s.dtype)
    inside = (jnp.abs(local[..., 1]) <= half[1]) & (jnp.abs(local[..., 2]) <= half[2])
    covered = inside & (force_s[:, None] > threshold)
    erased_sm = jnp.cumsum(covered, axis=0) > 0
    return jnp.mean(erased_sm, axis=1), erased_sm[-1]


def pad_batch(tree, size):
    """Pads every leaf's leading axis to ``size`` by repeating the last row."""
    def pad(a):
        a = np.asarray(a)
        if a.shape[0] > size:
            raise ValueError(f"batch of {a.shape[0]} exceeds the bucket size {size}")
        return np.concatenate([a, np.repeat(a[-1:], size - a.shape[0], axis=0)])
    return jax.tree.map(pad, tree)


_PROGRAMS: dict = {}  # jitted batched rollouts, one per model value


def rollout_program(mx):
    """``jit(vmap(rollout))`` over episodes for the model ``mx`` (one per model value).

    The model's arrays are compiled in as constants, as the scene always was
    (so results equal the earlier runs bit for bit); to batch model fields,
    ``vmap`` :func:`rollout` itself.  Called as ``program(ctrl, grasp_height_b,
    board_offset_b3)``; equal models (:func:`~tpsn_jax.sim.insertion.model_fingerprint`)
    share the program and its compilations.
    """
    key = insertion.model_fingerprint(mx)
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= 4:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = jax.jit(jax.vmap(functools.partial(rollout, mx)))
    return _PROGRAMS[key]


def _metrics(rec: Rollout, marks_bm3):
    return jax.vmap(erasing_metrics)(rec.force, rec.eraser_pos, rec.eraser_rot, marks_bm3)


metrics_jit = jax.jit(_metrics)
