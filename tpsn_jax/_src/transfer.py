"""The multi-demonstration transfer pipeline (seed 001 chapter 2) as one function.

1. Register every demonstration cloud to the test cloud (bidirectional
   TPS-RPM, batched with ``vmap``).
2. Warp each demo's gripper poses (``cross`` orthonormalisation) and its
   forces and torques (Jacobian at the original gripper positions).
3. Pick the reference demo: the lowest registration cost (the demo closest to
   the test scene), and align every demo to it in time with DTW on the
   weighted position / rotation / velocity / force / torque cost.
4. Mean trajectory (positions; rotations averaged and re-orthonormalised),
   mean forces and torques, and the time-varying translational gains of
   :func:`~tpsn_jax.learn_impedance`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from tpsn_jax._src import anneal, dtw, impedance, trajectory, validate


class TransferResult(NamedTuple):
    """Output of :func:`transfer_demos` (``K`` demos, ``T`` steps).

    Attributes:
      registration_cost: ``(K,)`` total registration cost of each demo.
      reference: index of the reference demo (lowest cost).
      warped_poses: ``(K, T, 4, 4)`` warped poses, before time alignment.
      aligned_poses: ``(K, T, 4, 4)`` warped poses on the reference's timeline.
      aligned_forces: ``(K, T, 3)`` warped forces on the reference's timeline.
      aligned_torques: ``(K, T, 3)`` warped torques on the reference's timeline.
      alignment: ``(K, T)`` index into each demo for every reference step.
      dtw_cost: ``(K,)`` DTW cost of each demo against the reference.
      mean_poses: ``(T, 4, 4)`` mean trajectory.
      mean_forces: ``(T, 3)``; mean_torques: ``(T, 3)``.
      impedance: :class:`~tpsn_jax.ImpedanceResult` for positions/forces.
    """

    registration_cost: jax.Array
    reference: jax.Array
    warped_poses: jax.Array
    aligned_poses: jax.Array
    aligned_forces: jax.Array
    aligned_torques: jax.Array
    alignment: jax.Array
    dtw_cost: jax.Array
    mean_poses: jax.Array
    mean_forces: jax.Array
    mean_torques: jax.Array
    impedance: impedance.ImpedanceResult


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """Static settings of :func:`transfer_demos` (hashable)."""

    n_iter: int = 20
    em_iter: int = 1
    sinkhorn_iters: int = 10
    band: Optional[float] = None
    dtw_weights: tuple = (("position", 1.0), ("rotation", 0.1), ("velocity", 1.0),
                          ("force", 1.0), ("torque", 1.0))

    def __post_init__(self):
        for name in ("n_iter", "em_iter", "sinkhorn_iters"):  # NumPy integers stored as ints
            object.__setattr__(self, name, validate.count(getattr(self, name), f"config.{name}"))


def _features(poses_tdd, forces_t3, torques_t3, dt):
    pos = poses_tdd[:, :3, 3]
    return dict(position=pos, rotation=poses_tdd[:, :3, :3],
                velocity=impedance.finite_difference_velocity(pos, dt), force=forces_t3,
                torque=torques_t3)


def transfer_core(clouds_knd, cloud_masks_kn, poses_ktdd, forces_kt3, torques_kt3, lengths_k,
                  test_md, test_mask_m, params, dt, kp0, kv0, sigma, *, config: TransferConfig):
    """Traceable pipeline; arguments already validated."""
    n_demo, t_len = poses_ktdd.shape[:2]

    def register(x, xm):
        res = anneal.tps_rpm_core(x, test_md, xm, test_mask_m, params, None,
                                  n_iter=config.n_iter, em_iter=config.em_iter,
                                  sinkhorn_iters=config.sinkhorn_iters, bidirectional=True)
        return res.f, res.total_cost

    f_k, cost_k = jax.vmap(register)(clouds_knd, cloud_masks_kn)

    def warp_one(f, poses, forces, torques):
        pos = poses[:, :3, 3]
        return (trajectory.warp_poses(f, poses), trajectory.warp_vectors(f, pos, forces),
                trajectory.warp_vectors(f, pos, torques))

    wposes, wforces, wtorques = jax.vmap(warp_one)(f_k, poses_ktdd, forces_kt3, torques_kt3)
    ref = jnp.argmin(cost_k)
    len_ref = lengths_k[ref]
    ref_feat = _features(wposes[ref], wforces[ref], wtorques[ref], dt)
    weights = dict(config.dtw_weights)

    def align(poses, forces, torques, length):
        feat = _features(poses, forces, torques, dt)
        cost = dtw.trajectory_cost_matrix(ref_feat, feat, weights)
        res = dtw.dtw(cost, len_a=len_ref, len_b=length, band=config.band)
        idx = dtw.alignment_index(res, t_len)
        return idx, res.cost

    idx_kt, dtw_cost = jax.vmap(align)(wposes, wforces, wtorques, lengths_k)
    take = jax.vmap(lambda a, i: a[i])
    a_poses, a_forces, a_torques = take(wposes, idx_kt), take(wforces, idx_kt), take(wtorques, idx_kt)
    mean_rot = trajectory.orthonormalize_cross(jnp.mean(a_poses[:, :, :3, :3], axis=0))
    mean_pos = jnp.mean(a_poses[:, :, :3, 3], axis=0)
    top = jnp.concatenate([mean_rot, mean_pos[:, :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.eye(4, dtype=top.dtype)[3], (t_len, 1, 4))
    mean_poses = jnp.concatenate([top, bottom], axis=1)
    imp = impedance.learn_impedance(a_poses[:, :, :3, 3], a_forces, dt=dt, sigma=sigma, kp0=kp0,
                                    kv0=kv0)
    return TransferResult(cost_k, ref, wposes, a_poses, a_forces, a_torques, idx_kt, dtw_cost,
                          mean_poses, jnp.mean(a_forces, axis=0), jnp.mean(a_torques, axis=0),
                          imp)


_transfer_jit = jax.jit(transfer_core, static_argnames=("config",))


def transfer_demos(demo_clouds, demo_poses, demo_forces, test_cloud, *, dt, kp0, kv0,
                   demo_torques=None, demo_cloud_masks=None, demo_lengths=None, test_mask=None,
                   sigma=1.0, bend_init=0.1, bend_final=1e-4, temp_init=0.01, temp_final=1e-4,
                   rot_coef=None, outlier_prior=0.1, outlier_frac=1e-2,
                   config: TransferConfig = TransferConfig()) -> TransferResult:
    """Transfers ``K`` demonstrations to a test scene and learns a variable-impedance law.

    Args:
      demo_clouds: ``(K, n, 3)`` demonstration scene clouds (padded; see
        ``demo_cloud_masks``), metres.
      demo_poses: ``(K, T, 4, 4)`` gripper poses (padded in time; see
        ``demo_lengths``).
      demo_forces: ``(K, T, 3)`` end-effector forces (N) in the demo scene.
      test_cloud: ``(m, 3)`` test scene cloud.
      dt: time step in seconds.
      kp0, kv0: ``(3, 3)`` prior gains (N/m, N s/m) for :func:`learn_impedance`.
      demo_torques: ``(K, T, 3)`` torques (N m), default zeros.
      demo_cloud_masks: ``(K, n)`` bool masks of the demo clouds.
      demo_lengths: ``(K,)`` valid lengths (default ``T``); the reference's
        timeline has its length, later steps repeat its last sample.
      test_mask: ``(m,)`` bool mask of the test cloud.
      sigma: temporal window of the impedance estimate (seconds).
      bend_init, bend_final, temp_init, temp_final, rot_coef, outlier_prior,
        outlier_frac: registration hyper-parameters (:func:`~tpsn_jax.tps_rpm_bij`).
      config: static :class:`TransferConfig` (iteration counts, DTW band and
        feature weights).

    Returns:
      :class:`TransferResult`.
    """
    if not isinstance(config, TransferConfig):
        raise TypeError(f"config must be a TransferConfig, got {type(config).__name__}")
    validate.band(config.band, "config.band")
    if not isinstance(config.dtw_weights, tuple) or not all(
            isinstance(kw, tuple) and len(kw) == 2 and isinstance(kw[0], str)
            for kw in config.dtw_weights):
        raise TypeError("config.dtw_weights must be a tuple of (feature name, weight) pairs, "
                        f"got {config.dtw_weights!r}")
    clouds = validate._as_array(demo_clouds, "demo_clouds")
    if clouds.ndim != 3 or clouds.shape[-1] != 3 or 0 in clouds.shape:
        raise ValueError(f"demo_clouds must be (K, n, 3) with K, n >= 1, got {tuple(clouds.shape)}")
    n_demo, n = clouds.shape[:2]
    x0, y_md, _, test_mask_m, params, _ = anneal.validate_rpm_args(
        clouds[0], test_cloud, None, test_mask, config.n_iter, config.em_iter, bend_init,
        bend_final, temp_init, temp_final, rot_coef, outlier_prior, outlier_frac,
        config.sinkhorn_iters)
    dt_type = x0.dtype
    validate._check_finite(clouds, "demo_clouds", dt_type)
    clouds = jnp.asarray(clouds, dt_type)
    poses = validate.array(demo_poses, "demo_poses", ndim=4, dtype=dt_type)
    if poses.shape[0] != n_demo or poses.shape[-2:] != (4, 4):
        raise ValueError(f"demo_poses must be ({n_demo}, T, 4, 4), got {tuple(poses.shape)}")
    t_len = poses.shape[1]
    if t_len < 2:
        raise ValueError(f"demo_poses needs T >= 2 steps (velocities are differenced), got "
                         f"{tuple(poses.shape)}")
    forces = validate.array(demo_forces, "demo_forces", shape=(n_demo, t_len, 3), dtype=dt_type)
    torques = (jnp.zeros_like(forces) if demo_torques is None
               else validate.array(demo_torques, "demo_torques", shape=forces.shape,
                                   dtype=dt_type))
    masks = validate.bool_masks(demo_cloud_masks, (n_demo, n), "demo_cloud_masks")
    lengths = validate.lengths(demo_lengths, n_demo, t_len, "demo_lengths")
    dt = validate.positive_scalar(dt, "dt", dt_type)
    sigma = validate.scalar(sigma, "sigma", dt_type, allow_zero=True)
    kp0 = validate.array(kp0, "kp0", shape=(3, 3), dtype=dt_type)
    kv0 = validate.array(kv0, "kv0", shape=(3, 3), dtype=dt_type)
    for key, weight in config.dtw_weights:
        validate.scalar(weight, f"config.dtw_weights[{key!r}]", dt_type, allow_zero=True)
    return _transfer_jit(clouds, masks, poses, forces, torques, lengths, y_md, test_mask_m, params,
                         dt, kp0, kv0, sigma, config=config)
