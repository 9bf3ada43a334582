"""Forward kinematics, Jacobian and damped-least-squares IK of the PR2 right arm, in JAX.

The chain (:class:`Chain`, read by :func:`arm_chain` from a MuJoCo model of a
scene with the arm, generated from the PR2 facts by
:func:`tpsn_jax.sim.model.build_mjcf`) is passed to every function here: seven
hinge joints whose body frames carry no rotation at zero angle, so the tool
pose is a product of translations and axis rotations.  The Jacobian is the
geometric one (``a_j x (p_tool - p_j)`` and ``a_j`` per hinge), the same
quantity as MuJoCo's ``mj_jac`` at the tool site (tested).  It is plain JAX on
a few constants, so it is cheap to compile and every physics backend tracks
identical joint targets.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import model as scene

ARM_JOINTS = ("r_shoulder_pan_joint", "r_shoulder_lift_joint", "r_upper_arm_roll_joint",
              "r_elbow_flex_joint", "r_forearm_roll_joint", "r_wrist_flex_joint",
              "r_wrist_roll_joint")


@dataclasses.dataclass(frozen=True)
class Chain:
    """The arm's kinematic chain (hashable: a static argument of compiled programs).

    Attributes (metres, unit axes; tuples of floats):
      root: ``(3,)`` the first joint body's parent origin in the world.
      offsets: ``(7, 3)`` each joint body's origin in its parent frame.
      axes: ``(7, 3)`` joint axes in the joint bodies' frames.
      tool: ``(3,)`` the tool site in the last body's frame.
      lower, upper: ``(7,)`` joint limits (rad), +-inf for the continuous rolls.
    """

    root: tuple
    offsets: tuple
    axes: tuple
    tool: tuple
    lower: tuple
    upper: tuple

    def arrays(self):
        """``(root, offsets, axes, tool, lower, upper)`` as float64 numpy arrays."""
        return tuple(np.asarray(a, float) for a in (self.root, self.offsets, self.axes,
                                                    self.tool, self.lower, self.upper))


def _tuples(a):
    a = np.asarray(a, float)
    return tuple(float(v) for v in a) if a.ndim == 1 else tuple(_tuples(r) for r in a)


def arm_chain(m) -> Chain:
    """The right arm's :class:`Chain` read from a ``mujoco.MjModel`` holding it.

    Works for every scene built on :func:`tpsn_jax.sim.model.build_mjcf`'s arm
    (insertion, erasing): the simulator's own numbers, with the joints of
    :data:`ARM_JOINTS` and the ``tool`` site.

    Raises:
      ValueError: if the arm is not a serial chain of unrotated hinge bodies
        under an unrotated child of the world.
    """
    import mujoco

    bodies = [int(m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)])
              for n in ARM_JOINTS]
    for i, b in enumerate(bodies):
        parent = int(m.body_parentid[b])
        if not np.allclose(m.body_quat[b], [1, 0, 0, 0]) or (
                i > 0 and parent != bodies[i - 1]):
            raise ValueError("the arm must be a serial chain of unrotated hinge bodies")
    root_body = int(m.body_parentid[bodies[0]])
    if not np.allclose(m.body_quat[root_body], [1, 0, 0, 0]) or m.body_parentid[root_body] != 0:
        raise ValueError("the arm's root must be an unrotated child of the world")
    joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINTS]
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    lower = np.where(m.jnt_limited[joints], m.jnt_range[joints, 0], -np.inf)
    upper = np.where(m.jnt_limited[joints], m.jnt_range[joints, 1], np.inf)
    return Chain(_tuples(m.body_pos[root_body]), _tuples(m.body_pos[bodies]),
                 _tuples(m.jnt_axis[joints]), _tuples(m.site_pos[site]), _tuples(lower),
                 _tuples(upper))


def pr2_chain() -> Chain:
    """The :class:`Chain` of the shipped insertion scene (:func:`tpsn_jax.sim.model.load_model`)."""
    return arm_chain(scene.load_model())


def _axis_rotation(axis, angle):
    """Rodrigues rotation ``(3, 3)`` about a unit ``axis`` by ``angle``."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]],
                  dtype=angle.dtype)
    eye = jnp.eye(3, dtype=angle.dtype)
    return eye + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def tool_pose_and_jacobian(chain: Chain, q7):
    """Tool position ``(3,)``, rotation ``(3, 3)`` and ``(6, 7)`` geometric Jacobian at ``q7``.

    ``chain`` is the arm (:func:`arm_chain`), ``q7`` the ``(7,)`` joint angles (rad).

    Rows 0-2 of the Jacobian are the tool point's linear velocity, rows 3-5
    the angular velocity (world frame), per unit joint velocity.
    """
    root, offsets, axes, tool, _, _ = chain.arrays()
    dt = q7.dtype
    rot = jnp.eye(3, dtype=dt)
    pos = jnp.asarray(root, dt)
    origins, world_axes = [], []
    for i in range(7):
        pos = pos + rot @ jnp.asarray(offsets[i], dt)
        axis = jnp.asarray(axes[i], dt)
        origins.append(pos)
        world_axes.append(rot @ axis)
        rot = rot @ _axis_rotation(axes[i], q7[i])
    tip = pos + rot @ jnp.asarray(tool, dt)
    a_j3 = jnp.stack(world_axes)
    jp = jnp.cross(a_j3, tip[None, :] - jnp.stack(origins))
    return tip, rot, jnp.concatenate([jp.T, a_j3.T], axis=0)


def joint_limits(chain: Chain):
    """``(lower (7,), upper (7,))`` of ``chain`` (rad), +-inf for the continuous rolls."""
    _, _, _, _, lo, hi = chain.arrays()
    return lo, hi


def rotation_error(r, r_target):
    """Small-angle rotation vector taking ``r`` to ``r_target`` (world frame)."""
    return 0.5 * (jnp.cross(r[:, 0], r_target[:, 0]) + jnp.cross(r[:, 1], r_target[:, 1])
                  + jnp.cross(r[:, 2], r_target[:, 2]))


def ik_solve(chain: Chain, q0, target, n_iter, damping=0.03, max_step=0.25, rot_weight=0.3):
    """``n_iter`` damped-least-squares steps from ``q0`` towards a ``(4, 4)`` tool pose.

    Steps are clipped to ``max_step`` rad and the joints to the limits; the
    rotation error is weighted by ``rot_weight`` (m per rad).  Returns ``(7,)``.
    """
    lo, hi = (jnp.asarray(a, q0.dtype) for a in joint_limits(chain))

    def body(_, q):
        pos, rot, jac = tool_pose_and_jacobian(chain, q)
        err = jnp.concatenate([target[:3, 3] - pos,
                               rot_weight * rotation_error(rot, target[:3, :3])])
        jw = jac.at[3:].multiply(rot_weight)
        dq = jw.T @ jnp.linalg.solve(jw @ jw.T + damping ** 2 * jnp.eye(6, dtype=q.dtype), err)
        dq = jnp.clip(dq, -max_step, max_step)
        return jnp.clip(q + dq, lo, hi)

    return jax.lax.fori_loop(0, n_iter, body, q0)


def inverse_kinematics(chain: Chain, poses_w44, q_seed, first_iters=150, iters=12):
    """Joint targets for a tool-pose trajectory (DLS, warm-started along the waypoints).

    Args:
      chain: the arm (:func:`arm_chain`; static under ``jit``).
      poses_w44: ``(W, 4, 4)`` tool poses (robot frame, m).
      q_seed: ``(7,)`` start of the first solve.
      first_iters, iters: DLS iterations for the first / every later waypoint.

    Returns:
      ``(q_w7, pos_err_w, rot_err_w)``: joint angles within the limits and the
      remaining position (m) and rotation (rad) errors.
    """
    poses_w44 = jnp.asarray(poses_w44)
    q0 = jnp.asarray(q_seed, poses_w44.dtype)
    q_first = ik_solve(chain, q0, poses_w44[0], first_iters)

    def step(q, target):
        q = ik_solve(chain, q, target, iters)
        pos, rot, _ = tool_pose_and_jacobian(chain, q)
        perr = jnp.linalg.norm(target[:3, 3] - pos)
        rerr = jnp.linalg.norm(rotation_error(rot, target[:3, :3]))
        return q, (q, perr, rerr)

    _, (q_w, perr, rerr) = jax.lax.scan(step, q_first, poses_w44)
    return q_w, perr, rerr
