r"""Gradient-based tuning of the insertion task's registration hyper-parameters.

Instead of simulating a grid (:mod:`tpsn_jax.sim.experiment`), each method's
continuous hyper-parameters are tuned by ``optax`` on the differentiable
surrogate of :mod:`tpsn_jax.sim.surrogate`, averaged over the *tuning*
episodes (every offset, the tuning perturbation seeds): no physics is run
while tuning.  Parameters are optimised in log space inside a box (projected
after every step); the best iterate by surrogate is kept.  The tuned settings
are then scored with simulated rollouts on the *held-out* seeds, the same
episodes as the grid search's held-out protocol.

**Which normals matter.**  With ``learn_normal_weights=True`` (TPSN-RPM) every
source normal's fit weight is multiplied by

.. math:: \omega_k = 2\,\sigma(\phi_k^T \theta),

a small parametric weighting of normals by site features :math:`\phi_k`
(:func:`normal_features`: bias, ``|u_x|, |u_y|, |u_z|`` of the normal, and a
one-hot of the object its site belongs to: needle, left pad, right pad, hole
walls).  ``theta = 0`` is the paper's uniform weighting; ``theta`` is learned by
gradient through TPSN-RPM together with the hyper-parameters.
"""

from __future__ import annotations

import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

import tpsn_jax as tj
from tpsn_jax.sim import episodes, insertion, methods, surrogate

# log-space boxes of the tuned hyper-parameters (the grid's keys), per method
BOUNDS = {
    "tps-rpm": dict(temp_init=(1e-3, 1e-1), bend_init=(1e-2, 3.0), bend_final=(1e-5, 3e-2),
                    outlier_prior=(1e-3, 1.0)),
}
BOUNDS["tps-rpm-then-tpsn"] = dict(BOUNDS["tps-rpm"], beta=(1e-4, 1.0))
BOUNDS["tps-rpma"] = dict(BOUNDS["tps-rpm"], eps=(1e-3, 5e-2))
BOUNDS["tpsn-rpm"] = dict(BOUNDS["tps-rpm"], beta_final=(1e-4, 1.0), normal_temp_init=(0.1, 4.0))
N_FEATURES = 8


class TuningProblem(NamedTuple):
    """The demonstration and a stack of test observations (leading axis ``b``).

    Attributes:
      demo_obs: ``(points (n, 3), sites (k, 3), normals (k, 3))`` of the demo scene.
      poses: ``(W, 4, 4)`` demo tool poses.
      test_points, test_sites, test_normals: ``(b, ...)`` test observations.
      features: ``(k, 8)`` :func:`normal_features` of the demo normals.
      grasp_index, insert_index: static waypoints of the surrogate.
      task: the task variant (static).
    """

    demo_obs: tuple
    poses: jax.Array
    test_points: jax.Array
    test_sites: jax.Array
    test_normals: jax.Array
    features: jax.Array
    grasp_index: int
    insert_index: int
    task: insertion.Task = insertion.DEFAULT_TASK


def tuning_problem(offsets, pad_shifts=None, demo: Optional[insertion.Demonstration] = None):
    """A :class:`TuningProblem` for test scenes at ``offsets`` (m) with optional pad shifts."""
    demo = insertion.demonstration() if demo is None else demo
    (ys, ss, vs), _ = episodes.test_observations(offsets, pad_shifts, demo.task)
    obs = tuple(jnp.asarray(a, jnp.float32) for a in (demo.points, demo.sites, demo.normals))
    gi, ii = surrogate.demo_indices(demo)
    return TuningProblem(obs, jnp.asarray(demo.poses, jnp.float32), jnp.asarray(ys),
                         jnp.asarray(ss), jnp.asarray(vs),
                         normal_features(demo.sites, demo.normals, demo.task), gi, ii, demo.task)


def normal_features(sites_k3, normals_k3, task: insertion.Task = insertion.DEFAULT_TASK):
    """``(k, 8)`` features of each demo normal: bias, ``|u|`` per axis, object one-hot.

    The object of a site (needle, left pad, right pad, hole walls) is read
    from the observation layout of
    :func:`~tpsn_jax.sim.insertion.scene_observation` for ``task`` by matching
    the site to the observed points (the needle slot is 0 when the needle is
    not observed).
    """
    obs = insertion.scene_observation(0.0, task=task)
    d2 = np.sum((np.asarray(sites_k3)[:, None, :] - obs.points[None, :, :]) ** 2, axis=-1)
    idx = np.argmin(d2, axis=1)
    slot = {"needle": 0, "left_pad": 1, "right_pad": 2, "hole": 3}
    group = np.zeros(len(idx), int)
    for name, (lo, hi) in obs.groups.items():
        group[(idx >= lo) & (idx < hi)] = slot[name]
    onehot = np.eye(4)[group]
    feats = np.concatenate([np.ones((len(idx), 1)), np.abs(np.asarray(normals_k3)), onehot], axis=1)
    return jnp.asarray(feats, jnp.float32)


def normal_weights(theta_f, feat_kf):
    """``2 sigmoid(feat @ theta)``: ``(k,)`` weights in (0, 2), 1 at ``theta = 0``."""
    return 2.0 * jax.nn.sigmoid(feat_kf @ theta_f)


def full_hyper(method: str, log_hp: dict, fixed: Optional[dict] = None) -> dict:
    """The method's keyword hyper-parameters from tuned log values (others: ``fixed``, defaults)."""
    hp = dict(methods.DEFAULTS[method], **(fixed or {}))
    hp.update({k: jnp.exp(v) for k, v in log_hp.items()})
    if method == "tpsn-rpm" and "beta_final" in log_hp:
        hp["beta_init"] = hp["beta_final"] / 100.0  # as the grid of experiment.grids
    return hp


def _warp(method: str, demo_obs, test_obs, hp: dict, weights_k=None):
    """Forward warp of one episode, differentiable in ``hp`` (remat through the anneal)."""
    x, xs, xu = demo_obs
    y, ys, yv = test_obs
    return methods.register(method, x, y, xs, xu, ys, yv, grad_mode="remat",
                            normal_weights=weights_k, **dict(methods.DEFAULTS[method], **hp))


def surrogate_terms(method: str, log_hp: dict, problem: TuningProblem, theta_f=None,
                    fixed: Optional[dict] = None):
    """Batched :class:`~tpsn_jax.sim.surrogate.SurrogateTerms` (axis ``b``) of a setting.

    ``fixed`` holds untuned keyword arguments (e.g. ``n_iter``), static.
    """
    hp = full_hyper(method, log_hp, fixed)
    wk = None
    if theta_f is not None:
        wk = normal_weights(theta_f, problem.features)

    def one(y, s, v):
        f = _warp(method, problem.demo_obs, (y, s, v), hp, wk)
        return surrogate.insertion_surrogate(tj.warp_poses(f, problem.poses), y,
                                             grasp_index=problem.grasp_index,
                                             insert_index=problem.insert_index,
                                             task=problem.task)

    return jax.vmap(one)(problem.test_points, problem.test_sites, problem.test_normals)


def surrogate_loss(method: str, log_hp: dict, problem: TuningProblem, theta_f=None,
                   fixed: Optional[dict] = None):
    """Mean surrogate loss over the problem's episodes (scalar)."""
    return jnp.mean(surrogate_terms(method, log_hp, problem, theta_f, fixed).loss)


class TuningResult(NamedTuple):
    """Outcome of :func:`tune`.

    Attributes:
      hyper: the best setting's keyword hyper-parameters (floats).
      theta: learned normal-weight parameters ``(8,)`` or None.
      history: surrogate loss at each evaluated iterate (``n_steps + 1``).
      best_step: index of the kept iterate.
      wall_time_s: seconds, compilation included.
      compile_time_s: seconds of the first (compiling) step.
      registrations: registrations differentiated (iterates x episodes).
    """

    hyper: dict
    theta: Optional[np.ndarray]
    history: np.ndarray
    best_step: int
    wall_time_s: float
    compile_time_s: float
    registrations: int


def _project(method, log_hp):
    out = {}
    for k, v in log_hp.items():
        lo, hi = BOUNDS[method][k]
        out[k] = jnp.clip(v, np.log(lo), np.log(hi))
    return out


def tune(method: str, problem: TuningProblem, *, n_steps: int = 20, learning_rate: float = 0.2,
         init: Optional[dict] = None, learn_normal_weights: bool = False,
         theta_learning_rate: float = 0.5, fixed: Optional[dict] = None) -> TuningResult:
    """Tunes ``method``'s hyper-parameters by Adam on the surrogate (log space, projected).

    Args:
      method: one of :data:`tpsn_jax.sim.methods.METHODS`.
      problem: the tuning episodes (:func:`tuning_problem`).
      n_steps: optimiser steps; ``n_steps + 1`` iterates are evaluated.
      learning_rate: Adam step in log units.
      init: starting hyper-parameters (default: :data:`methods.DEFAULTS`,
        clipped into :data:`BOUNDS`).
      learn_normal_weights: also learn the normal weighting (``tpsn-rpm`` only).
      theta_learning_rate: Adam step of the normal-weight parameters.
      fixed: untuned keyword arguments of the method (e.g. ``n_iter``).

    Returns:
      :class:`TuningResult`.
    """
    if method not in BOUNDS:
        raise ValueError(f"method must be one of {tuple(BOUNDS)}, got {method!r}")
    if learn_normal_weights and method != "tpsn-rpm":
        raise ValueError("learn_normal_weights needs method='tpsn-rpm'")
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    start = dict(methods.DEFAULTS[method], outlier_prior=0.1, **(init or {}))
    params = {"log_hp": _project(method, {k: jnp.log(jnp.float32(start[k]))
                                          for k in BOUNDS[method]})}
    labels = {"log_hp": "hp"}
    if learn_normal_weights:
        params["theta"] = jnp.zeros((N_FEATURES,), jnp.float32)
        labels["theta"] = "theta"
    opt = optax.multi_transform({"hp": optax.adam(learning_rate),
                                 "theta": optax.adam(theta_learning_rate)}, labels)

    def loss_fn(p, prob):
        return surrogate_loss(method, p["log_hp"], prob, p.get("theta"), fixed)

    def step(p, state, prob):
        loss, grad = jax.value_and_grad(loss_fn)(p, prob)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, jnp.zeros_like(g)), grad)
        upd, state = opt.update(grad, state, p)
        new = optax.apply_updates(p, upd)
        new = dict(new, log_hp=_project(method, new["log_hp"]))
        return loss, new, state

    arrays = problem._replace(grasp_index=None, insert_index=None, task=None)
    static = (problem.grasp_index, problem.insert_index, problem.task)

    def prob_of(a):
        return a._replace(grasp_index=static[0], insert_index=static[1], task=static[2])

    step_p = jax.jit(lambda p, s, a: step(p, s, prob_of(a)))
    state = opt.init(params)
    t0 = time.perf_counter()
    history, iterates = [], []
    compile_time = 0.0
    for i in range(n_steps):
        loss, new, state = step_p(params, state, arrays)
        loss = float(loss)
        if i == 0:
            compile_time = time.perf_counter() - t0
        history.append(loss)
        iterates.append(params)
        params = new
    # the last iterate's loss from the same compiled step (its update is discarded)
    history.append(float(step_p(params, state, arrays)[0]))
    iterates.append(params)
    wall = time.perf_counter() - t0
    hist = np.asarray(history)
    best = int(np.nanargmin(np.where(np.isfinite(hist), hist, np.inf)))
    bp = iterates[best]
    hyper = {k: (v if isinstance(v, int) else float(v))
             for k, v in full_hyper(method, bp["log_hp"], fixed).items()}
    theta = np.asarray(bp["theta"]) if "theta" in bp else None
    n_eps = int(problem.test_points.shape[0])
    return TuningResult(hyper, theta, hist, best, wall, compile_time, (n_steps + 1) * n_eps)


def evaluate(method: str, hyper: dict, offsets, pad_shifts=None, theta=None,
             demo: Optional[insertion.Demonstration] = None, backend: str = "auto",
             model: Optional[insertion.SceneModel] = None):
    """Simulated rollouts of a setting: ``(success_b, outcome, timings)``.

    The same pipeline as :func:`tpsn_jax.sim.episodes.run_episodes` (register,
    warp the demo's poses, IK, physics on ``backend``), with optional learned
    normal weights; ``model`` is the scene's
    :class:`~tpsn_jax.sim.insertion.SceneModel` (default: built for ``demo.task``).
    """
    demo = insertion.demonstration() if demo is None else demo
    model = insertion.build_model(demo.task) if model is None else model
    (ys, ss, vs), hole_offsets = episodes.test_observations(offsets, pad_shifts, demo.task)
    obs = tuple(jnp.asarray(a, jnp.float32) for a in (demo.points, demo.sites, demo.normals))
    poses = jnp.asarray(demo.poses, jnp.float32)
    hp = {k: (v if isinstance(v, int) else jnp.float32(v)) for k, v in hyper.items()}
    wk = None
    if theta is not None:
        wk = normal_weights(jnp.asarray(theta, jnp.float32),
                            normal_features(demo.sites, demo.normals, demo.task))
    reg = jax.jit(jax.vmap(lambda y, s, v: tj.warp_poses(_warp(method, obs, (y, s, v), hp, wk),
                                                          poses)))
    t0 = time.perf_counter()
    warped = jax.block_until_ready(reg(ys, ss, vs))
    t1 = time.perf_counter()
    outcome, _, _ = episodes.execute_episodes(model, np.asarray(warped), hole_offsets,
                                              demo.grasp_step, demo.task, backend=backend)
    t2 = time.perf_counter()
    return outcome.success, outcome, dict(register_s=t1 - t0, execute_s=t2 - t1)
