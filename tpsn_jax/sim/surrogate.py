r"""A differentiable surrogate of insertion success, computed from the warp alone.

The simulator decides success from the needle's final pose (see
:func:`tpsn_jax.sim.insertion.success_margins`); contact physics is not
differentiable, but the pose the warped demonstration *commands* is.  The
surrogate predicts the needle's pose along the warped path by carrying the
needle rigidly with the tool from the grasp waypoint,

.. math:: N_t = P_t \, P_g^{-1} \, N_0,

(``P_t`` the warped tool poses, ``g`` the grasp waypoint, ``N_0`` the needle's
start pose in the test scene), and scores the poses of the insertion phase
against the test hole, all from the test scene's observation:

* hole centre ``c`` = mean of the hole-wall corners, hole axis ``a`` = the
  normal of the right pad's top face (least-spread direction of the pad's
  corners, pointing up), pad bottom = lowest hole corner along ``a``;
* lateral: where the needle axis crosses the pad's mid-plane, its offset from
  ``c`` in the plane, per axis, over the hole's clearance (squared, summed,
  averaged over the insertion waypoints): a needle off by more than the
  clearance hits the rim;
* angle: ``sin^2`` of the angle between needle axis and hole axis over
  ``sin^2(MAX_ANGLE_DEG)`` (final pose);
* depth: ``relu(2 MIN_DEPTH - depth)^2 / MIN_DEPTH^2`` with ``depth`` the
  lowest needle corner's distance below the pad bottom (final pose).

The needle's start pose is the task's (test scenes move only the right pad).

``loss = lateral + angle + depth`` (unitless; 0 for a perfect transfer); the
predicted success asks the simulator's depth and angle rules of the predicted
final pose and an axis within the clearance at every insertion waypoint.  The
needle is upright at the start (as in every scene of the task); the pad and
hole points are read from the observation layout of
:func:`tpsn_jax.sim.insertion.scene_observation` for the task.  The
surrogate ignores contact (a needle grazing the rim may still go in, or be
tilted out): on the held-out episodes of ``benchmarks/results/tuning`` its
predicted success agrees with the simulator on 67-100 % of the episodes, and
every disagreement there was a predicted failure that succeeded.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax.sim import insertion

INSERT_TIME = 2.05  # s: the demo's descent into the hole starts here


class SurrogateTerms(NamedTuple):
    """Surrogate of one episode (leading batch axes allowed).

    Attributes:
      loss: scalar, ``lateral + angle + depth`` (unitless).
      lateral, angle, depth: the three terms.
      lateral_m: ``(2,)`` in-plane offset of the final needle axis from the hole centre (m).
      angle_rad: final angle between needle axis and hole axis (rad).
      depth_m: predicted insertion depth below the pad bottom (m).
      success: bool, predicted success: the simulator's depth and angle rules on the
        predicted final pose, and every insertion waypoint within the clearance.
    """

    loss: jax.Array
    lateral: jax.Array
    angle: jax.Array
    depth: jax.Array
    lateral_m: jax.Array
    angle_rad: jax.Array
    depth_m: jax.Array
    success: jax.Array


def _group(task, name):
    return slice(*insertion.scene_observation(0.0, task=task).groups[name])


def hole_frame(points_m3, task: insertion.Task = insertion.DEFAULT_TASK):
    """Hole centre ``(3,)``, unit axis ``(3,)`` (up) and pad-bottom height along it, from points.

    Args:
      points_m3: ``(n, 3)`` test-scene points (layout of ``scene_observation`` for ``task``).
    """
    hole = points_m3[_group(task, "hole")]
    pad = points_m3[_group(task, "right_pad")]
    centre = jnp.mean(hole, axis=0)
    dev = pad - jnp.mean(pad, axis=0)
    _, vecs = jnp.linalg.eigh(dev.T @ dev)
    axis = vecs[:, 0]
    axis = jnp.where(axis[2] < 0, -axis, axis)
    bottom = jnp.min(hole @ axis)
    return jax.lax.stop_gradient(centre), jax.lax.stop_gradient(axis), jax.lax.stop_gradient(bottom)


def needle_start_pose(task: insertion.Task = insertion.DEFAULT_TASK, dtype=jnp.float32):
    """``(4, 4)`` start pose of the needle: upright on the left pad (the same in every scene)."""
    return jnp.eye(4, dtype=dtype).at[:3, 3].set(jnp.asarray(task.needle_start, dtype))


def _inverse_pose(p44):
    r = p44[:3, :3]
    t = p44[:3, 3]
    return jnp.eye(4, dtype=p44.dtype).at[:3, :3].set(r.T).at[:3, 3].set(-(r.T @ t))


def insertion_surrogate(warped_poses_w44, test_points_m3, *, grasp_index: int,
                        insert_index: int,
                        task: insertion.Task = insertion.DEFAULT_TASK) -> SurrogateTerms:
    """Surrogate of insertion success for one warped tool trajectory.

    Args:
      warped_poses_w44: ``(W, 4, 4)`` warped tool poses (metres, robot frame),
        e.g. ``warp_poses(f, demo.poses)``.
      test_points_m3: ``(n, 3)`` the test scene's observed points.
      grasp_index: waypoint of the grasp (static int).
      insert_index: first waypoint of the insertion phase (static int).
      task: the task variant (static).

    Returns:
      :class:`SurrogateTerms`.
    """
    dt = warped_poses_w44.dtype
    centre, axis, bottom = hole_frame(test_points_m3, task)
    rel = _inverse_pose(warped_poses_w44[grasp_index]) @ needle_start_pose(task, dt)
    needle_w44 = warped_poses_w44[insert_index:] @ rel
    pos_w3 = needle_w44[:, :3, 3]
    ax_w3 = needle_w44[:, :3, 2]
    ax_w3 = ax_w3 / jnp.sqrt(jnp.sum(ax_w3 * ax_w3, axis=-1, keepdims=True))
    cos_w = ax_w3 @ axis
    safe_cos = jnp.where(jnp.abs(cos_w) > 1e-3, cos_w, jnp.full_like(cos_w, 1e-3))
    # needle axis at the pad mid-plane (through the hole centre, normal = axis)
    at_mid_w3 = pos_w3 + ax_w3 * (((centre - pos_w3) @ axis) / safe_cos)[:, None]
    off_w3 = at_mid_w3 - centre
    off_w3 = off_w3 - (off_w3 @ axis)[:, None] * axis
    lateral_w2 = off_w3[:, :2]
    lateral = jnp.mean(jnp.sum((lateral_w2 / task.clearance) ** 2, axis=-1))
    sin2 = jnp.maximum(1.0 - cos_w[-1] ** 2, 0.0)
    angle = sin2 / np.sin(np.radians(insertion.MAX_ANGLE_DEG)) ** 2
    half = jnp.asarray(task.needle_half, dt)
    signs = jnp.asarray([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dt)
    corners = pos_w3[-1] + (signs * half) @ needle_w44[-1, :3, :3].T
    depth_m = bottom - jnp.min(corners @ axis)
    depth = jnp.maximum(2.0 * insertion.MIN_DEPTH - depth_m, 0.0) ** 2 / insertion.MIN_DEPTH ** 2
    angle_rad = jnp.arccos(jnp.clip(jnp.abs(jax.lax.stop_gradient(cos_w[-1])), 0.0, 1.0))
    success = ((depth_m >= insertion.MIN_DEPTH)
               & (jnp.max(jnp.abs(lateral_w2)) <= task.clearance)
               & (angle_rad <= np.radians(insertion.MAX_ANGLE_DEG)))
    return SurrogateTerms(lateral + angle + depth, lateral, angle, depth, lateral_w2[-1],
                          angle_rad, depth_m, success)


def demo_indices(demo: insertion.Demonstration):
    """``(grasp_index, insert_index)`` waypoints of a demonstration (static ints)."""
    grasp = int(round(demo.grasp_step / insertion.STEPS_PER_WAYPOINT))
    insert = int(np.searchsorted(demo.times, INSERT_TIME - 1e-9))
    return grasp, insert
