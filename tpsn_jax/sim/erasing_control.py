r"""Controllers of the erasing task: the kinematic baseline and learned variable impedance.

* **kinematic baseline**: the warped reference demo tracked by the joint
  position servos with the default PD gains;
* **variable impedance** (seed 001 §2.5.4): the mean warped trajectory, joint
  gains ``K^theta_t = J_t^T K_t J_t + K_pd`` (learned translational gains at
  the tool point, ``K_pd`` = 1 % of the default gains) and feed-forward
  ``J_t^T [u_bar_t; tau_bar_t]`` (mean warped force and torque).

Deviations from the paper, on purpose: the Jacobian of the feed-forward term
is taken at the desired joints ``theta_t`` (precomputed by :func:`plan`, like
the gains) rather than at the observed ones; the learned gains are
translational only (``transfer_demos`` learns position/force gains), so the
impedance controller holds the eraser's orientation with a fixed, modest
stiffness (:data:`ROT_KP`, :data:`ROT_KV` at the tool, ``J_r^T k J_r``) on top
of the 1 % joint floor and the feed-forward torque.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import kinematics

PD_FLOOR = 0.01  # fraction of the default gains kept under the impedance controller
# orientation stiffness of the impedance controller at the tool (N m/rad, N m s/rad): the learned
# gains are translational only, so the eraser's orientation gets a fixed, modest stiffness
ROT_KP = 30.0
ROT_KV = 1.0
# IK seed for the pointing-down posture above the board (from a multi-start DLS search)
IK_SEED = (-0.285, 0.032, -1.425, -1.298, -1.642, -1.703, -2.136)


class Controller(NamedTuple):
    """Per-episode controller arrays (leading batch axis under ``vmap``).

    Attributes:
      q_ref: ``(W, 7)`` desired joint angles at 20 Hz (rad).
      kp_joint: ``(W, 7, 7)`` explicit joint stiffness on top of the servos (N m/rad).
      kv_joint: ``(W, 7, 7)`` explicit joint damping (N m s/rad).
      tau_ff: ``(W, 7)`` feed-forward joint torque (N m).
      servo_scale: scale of the default servo gains (1 baseline, 0.01 impedance floor).
    """

    q_ref: jax.Array
    kp_joint: jax.Array
    kv_joint: jax.Array
    tau_ff: jax.Array
    servo_scale: jax.Array


def plan(chain: kinematics.Chain, poses_bw44):
    """IK along each trajectory and the ``(6, 7)`` tool Jacobians at the solutions.

    Damped least squares from :data:`IK_SEED`, warm-started along the
    waypoints, as :func:`tpsn_jax.sim.insertion.inverse_kinematics`.

    Args:
      chain: the arm (``erasing_scene.build_model().chain``; static under ``jit``).
      poses_bw44: ``(B, W, 4, 4)`` tool poses (m).

    Returns:
      ``(q_bw7, jac_bw67, pos_err_bw)``: joints (rad), Jacobians, IK position errors (m).
    """
    def one(poses):
        q0 = kinematics.ik_solve(chain, jnp.asarray(IK_SEED, poses.dtype), poses[0], 150)

        def step(q, target):
            q = kinematics.ik_solve(chain, q, target, 12)
            pos, _, jac = kinematics.tool_pose_and_jacobian(chain, q)
            return q, (q, jac, jnp.linalg.norm(target[:3, 3] - pos))

        _, out = jax.lax.scan(step, q0, poses)
        return out
    return jax.vmap(one)(poses_bw44)


plan_jit = jax.jit(plan, static_argnums=0)


def kinematic_controller(q_w7) -> Controller:
    """The baseline: track joint targets with the default PD gains, no force term."""
    q_w7 = jnp.asarray(q_w7)
    n, dt = q_w7.shape[0], q_w7.dtype
    zeros = jnp.zeros((n, 7, 7), dt)
    return Controller(q_w7, zeros, zeros, jnp.zeros((n, 7), dt), jnp.asarray(1.0, dt))


def impedance_controller(q_w7, jac_w67, kp_w33, kv_w33, force_w3, torque_w3, rot_kp=ROT_KP,
                         rot_kv=ROT_KV) -> Controller:
    r"""The learned variable-impedance controller in joint space (§2.5.4).

    ``K^theta_t = J_t^T K_t J_t + K_pd`` with ``J_t`` the translational tool
    Jacobian at the desired joints and ``K_pd`` 1 % of the default gains (the
    servos, scaled); feed-forward ``J_t^T [u_bar_t; tau_bar_t]``.

    Args:
      q_w7: ``(W, 7)`` desired joints (IK of the mean warped trajectory), rad.
      jac_w67: ``(W, 6, 7)`` tool Jacobians at ``q_w7`` (translation rows first).
      kp_w33, kv_w33: ``(W, 3, 3)`` learned translational gains (N/m, N s/m).
      force_w3, torque_w3: ``(W, 3)`` mean warped force (N) and torque (N m).
      rot_kp, rot_kv: fixed orientation stiffness / damping at the tool
        (N m/rad, N m s/rad), added as ``J_r^T k J_r`` (the learned gains are
        translational).

    Returns:
      :class:`Controller`.
    """
    from tpsn_jax._src.impedance import joint_space_gains

    q_w7 = jnp.asarray(q_w7)
    dt = q_w7.dtype
    jac_p = jac_w67[:, :3]
    zero = jnp.zeros((7, 7), dt)
    jac_r = jac_w67[:, 3:]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dt), kp_w33.shape)
    kp_joint = (joint_space_gains(jac_p, kp_w33, zero)
                + joint_space_gains(jac_r, rot_kp * eye, zero))
    kv_joint = (joint_space_gains(jac_p, kv_w33, zero)
                + joint_space_gains(jac_r, rot_kv * eye, zero))
    wrench = jnp.concatenate([force_w3, torque_w3], axis=-1)
    tau_ff = jnp.einsum("wri,wr->wi", jac_w67, wrench)
    return Controller(q_w7, kp_joint, kv_joint, tau_ff, jnp.asarray(PD_FLOOR, dt))


def stack(ctrls):
    """Stacks :class:`Controller` s (numpy, new leading axis)."""
    return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *ctrls)
