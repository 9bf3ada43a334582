"""Batched insertion episodes: register demo -> test scene, warp the demo, IK, physics.

A batch of episodes of one registration method runs as two compiled programs:
the registrations and pose warps of every episode in one ``jit(vmap(...))``
(hyper-parameters and test scenes are batched arrays), then IK and MJX physics
of every episode in :func:`tpsn_jax.sim.insertion.execute_jit`.  The test
scenes' observations come from the scene geometry only (no simulator state).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

import tpsn_jax as tj
from tpsn_jax._src import sharding
from tpsn_jax.sim import insertion

METHODS = ("tps_rpm", "tps_rpm_then_tpsn", "tps_rpma", "tpsn_rpm")

# default hyper-parameters per method (metre-scale scene; temperatures in m^2)
DEFAULTS = {
    "tps_rpm": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4),
    "tps_rpm_then_tpsn": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4,
                              beta=1e-2),
    "tps_rpma": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4, eps=0.01),
    "tpsn_rpm": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4,
                     normal_temp_init=0.5, normal_temp_final=0.05, beta_init=1e-4,
                     beta_final=1e-2),
}


def register(method: str, demo_obs, test_obs, **hp):
    """Registers the demo scene's observation onto a test scene's with ``method``.

    Args:
      method: one of :data:`METHODS`.
      demo_obs, test_obs: ``(points, sites, normals)`` tuples (arrays).
      **hp: the method's keyword hyper-parameters (defaults: :data:`DEFAULTS`).

    Returns:
      The forward warp (a spline).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    kw = dict(DEFAULTS[method], **hp)
    x, xs, xu = demo_obs
    y, ys, yv = test_obs
    if method == "tps_rpm":
        return tj.tps_rpm(x, y, **kw).f
    if method == "tps_rpm_then_tpsn":
        return tj.tps_rpm_then_tpsn(x, y, xs, xu, ys, yv, **kw).f
    if method == "tps_rpma":
        return tj.tps_rpma(x, y, xs, xu, ys, yv, **kw).f
    return tj.tpsn_rpm(x, y, xs, xu, ys, yv, **kw).f


class EpisodeBatch(NamedTuple):
    """Outcomes of a batch of episodes and where the time went.

    Attributes:
      outcome: :class:`~tpsn_jax.sim.insertion.Outcome` with leading axis B.
      offsets: ``(B,)`` pad offsets (m).
      ik_error: ``(B,)`` worst IK position error along each trajectory (m).
      timings: dict of seconds: ``register_compile``, ``register_run``,
        ``execute_compile``, ``execute_run``.
      physics_steps: physics steps per episode.
    """

    outcome: insertion.Outcome
    offsets: np.ndarray
    ik_error: np.ndarray
    timings: dict
    physics_steps: int


def _execute_one(poses_w44, hole_offset_3, grasp_step):
    """:func:`~tpsn_jax.sim.insertion.execute` for one episode (un-batched)."""
    out = insertion.execute(poses_w44[None], hole_offset_3[None], grasp_step)
    return jax.tree.map(lambda a: a[0], out)


@functools.lru_cache(maxsize=8)
def _sharded_execute(mesh, grasp_step: int):
    """One sharded episode program per (mesh, grasp step): compiled once, reused by every method."""
    return sharding.sharded_vmap(functools.partial(_execute_one, grasp_step=grasp_step), mesh)


def test_observations(offsets, pad_shifts=None):
    """Stacked observations ``(points, sites, normals)`` and hole displacements for offsets."""
    offsets = np.asarray(offsets, float)
    shifts = np.zeros((len(offsets), 2)) if pad_shifts is None else np.asarray(pad_shifts, float)
    obs = [insertion.scene_observation(o, s) for o, s in zip(offsets, shifts)]
    stack = lambda i: np.stack([o[i] for o in obs]).astype(np.float32)
    hole_offset = np.stack([[-o + s[0], s[1], 0.0] for o, s in zip(offsets, shifts)])
    return (stack(0), stack(1), stack(2)), hole_offset.astype(np.float32)


def run_episodes(method: str, offsets, hyper: Optional[dict] = None, pad_shifts=None,
                 demo: Optional[insertion.Demonstration] = None, mesh=None) -> EpisodeBatch:
    """Runs one episode per offset (and per row of batched hyper-parameters).

    Args:
      method: registration method (:data:`METHODS`).
      offsets: ``(B,)`` right-pad displacements towards the robot (m).
      hyper: dict of hyper-parameters, each a scalar or a ``(B,)`` array.
      pad_shifts: optional ``(B, 2)`` extra pad perturbations (m).
      demo: the demonstration (default :func:`~tpsn_jax.sim.insertion.demonstration`).
      mesh: optional 1-D device mesh (:func:`tpsn_jax.batch_mesh`): registrations
        and episodes are split across its devices with ``shard_map`` (the
        batch is padded to a multiple of the device count); results equal the
        single-device run.

    Returns:
      :class:`EpisodeBatch`.
    """
    demo = insertion.demonstration() if demo is None else demo
    offsets = np.asarray(offsets, float)
    b = len(offsets)
    hyper = {k: np.broadcast_to(np.asarray(v, np.float32), (b,)) for k, v in (hyper or {}).items()}
    (ys, ss, vs), hole_offsets = test_observations(offsets, pad_shifts)
    demo_obs = tuple(np.asarray(a, np.float32) for a in (demo.points, demo.sites, demo.normals))
    poses = jnp.asarray(demo.poses, jnp.float32)

    def warp_one(y, s, v, hp):
        f = register(method, demo_obs, (y, s, v), **hp)
        return tj.warp_poses(f, poses)

    if mesh is None:
        reg = jax.jit(jax.vmap(warp_one))
        reg_lower = lambda *a: (reg.lower(*a), a, b)
        exe_lower = lambda *a: (insertion.execute_jit.lower(*a, grasp_step=demo.grasp_step), a, b)
        unpad = lambda out, n: out
    else:
        reg_map = sharding.sharded_vmap(warp_one, mesh)
        exe_map = _sharded_execute(mesh, demo.grasp_step)
        reg_lower, exe_lower, unpad = reg_map.lower, exe_map.lower, reg_map.unpad
    timings = {}
    t0 = time.perf_counter()
    lowered, placed, _ = reg_lower(ys, ss, vs, hyper)
    reg_c = lowered.compile()
    timings["register_compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    warped = unpad(jax.block_until_ready(reg_c(*placed)), b)
    timings["register_run"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    lowered, placed, _ = exe_lower(warped, jnp.asarray(hole_offsets))
    exe_c = lowered.compile()
    timings["execute_compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    outcome, _, ik_err = unpad(jax.block_until_ready(exe_c(*placed)), b)
    timings["execute_run"] = time.perf_counter() - t0
    steps = demo.poses.shape[0] * insertion.STEPS_PER_WAYPOINT
    return EpisodeBatch(jax.tree.map(np.asarray, outcome), offsets, np.asarray(ik_err).max(axis=1),
                        timings, steps)
