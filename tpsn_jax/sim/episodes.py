"""Batched insertion episodes: register demo -> test scene, warp the demo, IK, physics.

A batch of episodes of one registration method runs as the registrations and
pose warps of every episode in one ``jit(vmap(...))`` (hyper-parameters and
test scenes are batched arrays), then IK and physics in fixed-size chunks that
share one compiled program across methods: MJX
(:func:`tpsn_jax.sim.insertion.execute`), or the JAX IK and MuJoCo's
threaded C simulator (:mod:`tpsn_jax.sim.mujoco_physics`).  The test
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
from tpsn_jax.sim import insertion, methods, mujoco_physics
from tpsn_jax.sim import model as scene_model

class EpisodeBatch(NamedTuple):
    """Outcomes of a batch of episodes and where the time went.

    Attributes:
      outcome: :class:`~tpsn_jax.sim.insertion.Outcome` with leading axis B.
      offsets: ``(B,)`` pad offsets (m).
      ik_error: ``(B,)`` worst IK position error along each trajectory (m).
      timings: dict of seconds: ``register_compile``, ``register_run``,
        ``execute_compile``, ``execute_run``.
      physics_steps: physics steps per episode.
      commanded: dict of ``(B,)`` arrays, the needle pose errors the warped
        trajectory commands (:func:`~tpsn_jax.sim.insertion.commanded_margins`):
        ``tilt``, ``yaw`` (rad), ``lateral``, ``entry`` and ``grasp`` (m).
      backend: the physics backend that ran (``"mjx"`` or ``"mujoco"``).
    """

    outcome: insertion.Outcome
    offsets: np.ndarray
    ik_error: np.ndarray
    timings: dict
    physics_steps: int
    commanded: dict
    backend: str = "mjx"


def _execute_one(poses_w44, hole_offset_3, mx, chain, grasp_step, task):
    """:func:`~tpsn_jax.sim.insertion.execute` for one episode (un-batched)."""
    out = insertion.execute(mx, chain, poses_w44[None], hole_offset_3[None], grasp_step, task)
    return jax.tree.map(lambda a: a[0], out)


def test_observations(offsets, pad_shifts=None, task: insertion.Task = insertion.DEFAULT_TASK):
    """Stacked observations ``(points, sites, normals)`` and hole displacements for offsets."""
    offsets = np.asarray(offsets, float)
    shifts = np.zeros((len(offsets), 2)) if pad_shifts is None else np.asarray(pad_shifts, float)
    obs = [insertion.scene_observation(o, s, task) for o, s in zip(offsets, shifts)]
    stack = lambda name: np.stack([getattr(o, name) for o in obs]).astype(np.float32)
    hole_offset = np.stack([[-o + s[0], s[1], 0.0] for o, s in zip(offsets, shifts)])
    return (stack("points"), stack("sites"), stack("normals")), hole_offset.astype(np.float32)


def _warp_fn(method: str, demo: insertion.Demonstration, fixed: dict):
    demo_obs = tuple(np.asarray(a, np.float32) for a in (demo.points, demo.sites, demo.normals))
    poses = jnp.asarray(demo.poses, jnp.float32)

    methods.check(method)
    x, xs, xu = demo_obs

    def warp_one(y, s, v, hp):
        f = methods.register(method, x, y, xs, xu, s, v,
                             **dict(methods.DEFAULTS[method], **fixed, **hp))
        return tj.warp_poses(f, poses)

    return warp_one


def registration_program(method: str, batch: int, hyper_keys, demo: insertion.Demonstration,
                         fixed: Optional[dict] = None):
    """The compiled batched registration + pose warp of :func:`run_episodes` (one device).

    Compiling it ahead (e.g. in a thread, while other episodes run) and passing
    it as ``run_episodes(..., program=)`` gives the same results.

    Args:
      method: registration method (:data:`tpsn_jax.sim.methods.METHODS`).
      batch: episodes per call (B).
      hyper_keys: names of the batched hyper-parameters (each a ``(B,)`` array).
      demo: the demonstration.
      fixed: shared keyword hyper-parameters, as in :func:`run_episodes`.

    Returns:
      A compiled function of ``(points, sites, normals, hyper)``, each with leading axis B.
    """
    (y1, s1, v1), _ = test_observations([0.0], task=demo.task)
    spec = lambda a: jax.ShapeDtypeStruct((batch,) + a.shape[1:], jnp.float32)
    hyper = {k: jax.ShapeDtypeStruct((batch,), jnp.float32) for k in hyper_keys}
    reg = jax.jit(jax.vmap(_warp_fn(method, demo, dict(fixed or {}))))
    return reg.lower(spec(y1), spec(s1), spec(v1), hyper).compile()


def run_episodes(method: str, offsets, hyper: Optional[dict] = None, pad_shifts=None,
                 demo: Optional[insertion.Demonstration] = None, mesh=None,
                 fixed: Optional[dict] = None, backend: str = "auto",
                 chunk: Optional[int] = None, program=None,
                 model: Optional[insertion.SceneModel] = None) -> EpisodeBatch:
    """Runs one episode per offset (and per row of batched hyper-parameters).

    Args:
      method: registration method (:data:`tpsn_jax.sim.methods.METHODS`).
      offsets: ``(B,)`` right-pad displacements towards the robot (m).
      hyper: dict of hyper-parameters, each a scalar or a ``(B,)`` array.
      pad_shifts: optional ``(B, 2)`` extra pad perturbations (m).
      demo: the demonstration (default :func:`~tpsn_jax.sim.insertion.demonstration`);
        its ``task`` sets the scene variant.
      mesh: optional 1-D device mesh (:func:`tpsn_jax.batch_mesh`): registrations
        and episodes are split across its devices with ``shard_map`` (the
        batch is padded to a multiple of the device count); registrations and
        IK equal the single-device run, and the MJX physics equals it up to
        float32 contact rounding, which depends on the batch size (about 1 mm
        of final needle position, the same as adding an episode to the batch).
      fixed: keyword hyper-parameters shared by every episode (not batched),
        e.g. ``rot_coef``.
      backend: physics backend, ``"auto"`` (MJX on an accelerator, C MuJoCo on
        CPU), ``"mjx"`` or ``"mujoco"`` (:func:`execute_episodes`).
      chunk: episodes per compiled IK / physics call.
      program: a :func:`registration_program` for this method, batch size and
        hyper-parameter names (single device only); its compile time is then
        not counted here.
      model: the scene's :class:`~tpsn_jax.sim.insertion.SceneModel` for
        ``demo.task`` (default: ``insertion.build_model(demo.task)``).

    Returns:
      :class:`EpisodeBatch`.
    """
    demo = insertion.demonstration() if demo is None else demo
    task = demo.task
    model = insertion.build_model(task) if model is None else model
    offsets = np.asarray(offsets, float)
    b = len(offsets)
    hyper = {k: np.broadcast_to(np.asarray(v, np.float32), (b,)) for k, v in (hyper or {}).items()}
    fixed = dict(fixed or {})
    (ys, ss, vs), hole_offsets = test_observations(offsets, pad_shifts, task)
    warp_one = _warp_fn(method, demo, fixed)
    backend = resolve_backend(backend, mesh)
    timings = {}
    t0 = time.perf_counter()
    if program is not None:
        if mesh is not None:
            raise ValueError("program= is for single-device runs (mesh=None)")
        reg_c, placed, unpad = program, (ys, ss, vs, hyper), (lambda out, n: out)
    elif mesh is None:
        placed, unpad = (ys, ss, vs, hyper), (lambda out, n: out)
        reg_c = jax.jit(jax.vmap(warp_one)).lower(*placed).compile()
    else:
        reg_map = sharding.sharded_vmap(warp_one, mesh)
        lowered, placed, _ = reg_map.lower(ys, ss, vs, hyper)
        reg_c, unpad = lowered.compile(), reg_map.unpad
    timings["register_compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    warped = unpad(jax.block_until_ready(reg_c(*placed)), b)
    timings["register_run"] = time.perf_counter() - t0
    outcome, ik_err, exe_t = execute_episodes(model, np.asarray(warped), hole_offsets,
                                              demo.grasp_step, task, backend=backend, mesh=mesh,
                                              chunk=chunk)
    timings.update(exe_t)
    steps = demo.poses.shape[0] * insertion.STEPS_PER_WAYPOINT
    holes = np.asarray(scene_model.RIGHT_PAD_CENTRE, float) + hole_offsets
    warped = np.asarray(warped)
    grasp_way = int(round(demo.grasp_step / insertion.STEPS_PER_WAYPOINT))
    commanded = insertion.commanded_margins(warped, grasp_way, holes, task)
    return EpisodeBatch(outcome, offsets, ik_err, timings, steps, commanded, backend)


BACKENDS = ("auto", "mjx", "mujoco")


def resolve_backend(backend: str = "auto", mesh=None) -> str:
    """``"mjx"`` or ``"mujoco"`` for a requested backend.

    ``"auto"`` is MJX when JAX's default device is an accelerator or a device
    mesh is given, MuJoCo's threaded C simulator on CPU.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "mjx" if (mesh is not None or jax.default_backend() != "cpu") else "mujoco"
    if backend == "mujoco" and mesh is not None:
        raise ValueError("mesh= splits MJX episodes over devices; use backend='mjx' with a mesh")
    return backend


def _pad_rows(a, size):
    a = np.asarray(a)
    return np.concatenate([a, np.repeat(a[-1:], size - a.shape[0], axis=0)]) if size > len(a) else a


_PROGRAMS: dict = {}  # compiled IK / episode programs by chunk shape and model


def _compiled(kind: str, chunk: int, n_way: int, grasp_step: int, task, mesh, chain, mx):
    """One compiled IK (+ MJX physics) program per chunk shape and model, shared by every method.

    Returns ``(program, compiled_now)``.  The MJX program has the model's
    arrays compiled in as constants (as the scene always was: results equal
    earlier runs bit for bit), one per model value
    (:func:`~tpsn_jax.sim.insertion.model_fingerprint`).
    """
    key = (kind, chunk, n_way, grasp_step, task, mesh, chain,
           insertion.model_fingerprint(mx) if kind == "mjx" else None)
    if key in _PROGRAMS:
        return _PROGRAMS[key], False
    poses = jax.ShapeDtypeStruct((chunk, n_way, 4, 4), jnp.float32)
    offs = jax.ShapeDtypeStruct((chunk, 3), jnp.float32)
    if kind == "ik":
        ik = jax.jit(jax.vmap(functools.partial(insertion.inverse_kinematics, chain)))
        program = ik.lower(poses).compile()
    elif mesh is None:
        program = jax.jit(functools.partial(insertion.execute, mx, chain, grasp_step=grasp_step,
                                            task=task)).lower(poses, offs).compile()
    else:
        program = sharding.sharded_vmap(functools.partial(
            _execute_one, mx=mx, chain=chain, grasp_step=grasp_step, task=task), mesh)
    if len(_PROGRAMS) >= 16:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = program
    return program, True


def execute_episodes(model: insertion.SceneModel, warped_bw44, hole_offsets_b3, grasp_step: int,
                     task: insertion.Task = insertion.DEFAULT_TASK, *, backend: str = "auto",
                     mesh=None, chunk: Optional[int] = None):
    """IK and physics for a batch of warped tool trajectories, in fixed-size chunks.

    Every chunk has the same shape (the last one padded by repeating its last
    episode), so one compiled program serves every batch and method.

    Args:
      model: the scene's :class:`~tpsn_jax.sim.insertion.SceneModel`
        (:func:`~tpsn_jax.sim.insertion.build_model` of ``task``).
      warped_bw44: ``(B, W, 4, 4)`` warped tool poses.
      hole_offsets_b3: ``(B, 3)`` right-pad displacements (m).
      grasp_step: physics step of the grasp.
      task: the task variant.
      backend: ``"auto"``, ``"mjx"`` or ``"mujoco"`` (:func:`resolve_backend`).
      mesh: optional device mesh (MJX only).
      chunk: episodes per compiled call (default 256 for MuJoCo, 512 for MJX).

    Returns:
      ``(outcome, ik_error_b, timings)``: numpy :class:`~tpsn_jax.sim.insertion.Outcome`,
      worst IK position error per episode (m), and seconds spent compiling /
      running (``execute_compile``, ``execute_run``).
    """
    backend = resolve_backend(backend, mesh)
    warped = np.asarray(warped_bw44, np.float32)
    offsets = np.asarray(hole_offsets_b3, np.float32)
    b, n_way = warped.shape[:2]
    if chunk is None:  # one chunk for a small batch; a given chunk is kept (shared shapes)
        chunk = min(256 if backend == "mujoco" else 512, max(b, 1))
    chunk = int(chunk)
    if mesh is not None:
        n_dev = mesh.shape["batch"]
        chunk = -(-chunk // n_dev) * n_dev
    timings = {"execute_compile": 0.0, "execute_run": 0.0}
    t0 = time.perf_counter()
    program, compiled = _compiled("ik" if backend == "mujoco" else "mjx", chunk, n_way,
                                  grasp_step, task, mesh, model.chain, model.mjx)
    if compiled:
        timings["execute_compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    outs, errs = [], []
    for lo in range(0, b, chunk):
        n = min(chunk, b - lo)
        p = _pad_rows(warped[lo:lo + n], chunk)
        o = _pad_rows(offsets[lo:lo + n], chunk)
        if backend == "mujoco":
            q, perr, _ = jax.block_until_ready(program(jnp.asarray(p)))
            out = mujoco_physics.simulate_batch(model.mj, np.asarray(q)[:n], o[:n], grasp_step,
                                                task)
            errs.append(np.asarray(perr)[:n].max(axis=1))
        else:
            out, _, perr = jax.block_until_ready(program(jnp.asarray(p), jnp.asarray(o)))
            out = jax.tree.map(lambda a: np.asarray(a)[:n], out)
            errs.append(np.asarray(perr)[:n].max(axis=1))
        outs.append(out)
    timings["execute_run"] = time.perf_counter() - t0
    outcome = jax.tree.map(lambda *a: np.concatenate(a), *outs)
    return outcome, np.concatenate(errs), timings
