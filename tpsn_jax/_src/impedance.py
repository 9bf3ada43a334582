r"""Variable-impedance control learned from several aligned demonstrations ("Learning Manipulation of Deformable Objects from Multiple Demonstrations", H. Lu, §2.5).

Model (eq. 2.5): at each time step the force is a linear-Gaussian function of
the state, ``u ~ N(K_p (q̄ - q) + K_v (q̄d - qd) + ū, C)``.  From the mean
``mu_t`` and covariance ``Sigma_t`` of ``z = (q, qd, u)`` over the demos:

* ``q̄_t, q̄d_t, ū_t`` are the per-step means over the demonstrations;
* ``K_p = -Sigma_uq Sigma_qq^{-1}``, ``K_v = -Sigma_uqd Sigma_qdqd^{-1}``.

**Temporal windowing** (§2.5.3): the empirical covariance at ``t`` pools the
samples of neighbouring steps ``tau`` with weights
``exp(-(tau - t)^2 / (2 sigma^2))`` (times in seconds).  Each sample enters as
its deviation from the demo mean *of its own step*, so the covariance measures
how the demonstrations differ, not how the trajectory moves inside the
window.  ``sigma -> 0`` gives per-step estimates.

**Prior** (§2.5.2): the MAP covariance under an inverse-Wishart prior,
``Sigma_t = (D Sigmâ_t + Psi) / (nu + D + P + 1)`` with ``D`` demos, ``P``
the dimension of ``z``, ``nu = P + 2`` and

* ``Psi_qq = Cov(Q) w_p``, ``Psi_qdqd = Cov(Qd) w_v`` (covariances of all
  warped poses / velocities, over demos and time),
* ``Psi_uq = -K_p0 Psi_qq``, ``Psi_uqd = -K_v0 Psi_qdqd`` (prior gains),
* ``Psi_qqd = 0`` and ``Psi_uu = K_p0 Psi_qq K_p0^T + K_v0 Psi_qdqd K_v0^T
  + Cov(U) w_u`` (not given in the text; any choice leaves the gains unchanged,
  this one keeps ``Psi`` positive definite).

**Clipping** (negative gains to zero): a matrix gain is symmetrised and
projected onto the positive semidefinite cone (eigenvalues clipped at 0);
``clip="none"`` keeps the raw gains.

**Joint space** (§2.5.4): ``K^theta = J^T K J + K_pd`` and the torque
``f = K_p^theta (theta_t - theta) + K_v^theta (thetad_t - thetad) + J^T ū``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tpsn_jax._src.linalg import einsum, mm


class ImpedanceResult(NamedTuple):
    """Learned time-varying impedance.

    Attributes:
      q_mean: ``(T, p)`` mean positions.
      qd_mean: ``(T, p)`` mean velocities.
      u_mean: ``(T, r)`` mean forces (feed-forward).
      kp: ``(T, r, p)`` position gains.
      kv: ``(T, r, p)`` velocity gains.
      cov: ``(T, P, P)`` MAP covariance of ``(q, qd, u)`` (``P = 2 p + r``).
    """

    q_mean: jax.Array
    qd_mean: jax.Array
    u_mean: jax.Array
    kp: jax.Array
    kv: jax.Array
    cov: jax.Array


def finite_difference_velocity(q_ktp, dt):
    """Central differences along time (one-sided at the ends): ``(..., T, p)``."""
    fwd = (q_ktp[..., 1:, :] - q_ktp[..., :-1, :]) / dt
    first = fwd[..., :1, :]
    last = fwd[..., -1:, :]
    mid = 0.5 * (fwd[..., 1:, :] + fwd[..., :-1, :])
    return jnp.concatenate([first, mid, last], axis=-2)


def _global_cov(x_ktp):
    flat = x_ktp.reshape(-1, x_ktp.shape[-1])
    dev = flat - jnp.mean(flat, axis=0, keepdims=True)
    return mm(dev.T, dev) / flat.shape[0]


def windowed_covariance(z_ktP, dt, sigma):
    """Per-step mean over demos and temporally windowed covariance of the deviations.

    Args:
      z_ktP: ``(D, T, P)`` aligned samples.
      dt: time step (seconds).
      sigma: window width (seconds); 0 means per-step.

    Returns:
      ``(mean_tP, cov_tPP)``; ``cov`` is the weighted ML covariance (weights
      normalised to sum 1 over the pooled samples).
    """
    n_demo, t_len, _ = z_ktP.shape
    mean_tP = jnp.mean(z_ktP, axis=0)
    dev = z_ktP - mean_tP[None]
    outer_tPP = einsum("ktp,ktq->tpq", dev, dev) / n_demo
    times = jnp.arange(t_len, dtype=z_ktP.dtype) * dt
    gap = times[:, None] - times[None, :]
    sig = jnp.asarray(sigma, z_ktP.dtype)
    pos = sig > 0
    safe = jnp.where(pos, sig, jnp.ones_like(sig))
    w_tt = jnp.where(pos, jnp.exp(-gap * gap / (2.0 * safe * safe)),
                     jnp.eye(t_len, dtype=z_ktP.dtype))
    w_tt = w_tt / jnp.sum(w_tt, axis=1, keepdims=True)
    cov = einsum("ts,spq->tpq", w_tt, outer_tPP)
    return mean_tP, cov


def psd_clip(k_rp):
    """Projects square gains onto the PSD cone: symmetrise, clip eigenvalues at 0."""
    sym = 0.5 * (k_rp + jnp.swapaxes(k_rp, -1, -2))
    vals, vecs = jnp.linalg.eigh(sym)
    vals = jnp.maximum(vals, 0.0)
    return einsum("...ij,...j,...kj->...ik", vecs, vals, vecs)


def _prior_block(cov_pp, weight):
    """``Cov * w`` plus a rounding-level ridge, so the prior stays positive definite.

    The ridge is ``eps * tr(Cov) / p`` (``1`` when every sample is equal: a robot at
    rest), times the weight.  Where the demonstrations do not move along a
    direction, the MAP gain along it is then the prior gain (``Psi_uq = -K_0 Psi_qq``).
    """
    p = cov_pp.shape[-1]
    dt = cov_pp.dtype
    level = jnp.trace(cov_pp) / p
    ridge = jnp.where(level > 0, float(jnp.finfo(dt).eps) * level, jnp.ones_like(level))
    return (cov_pp + ridge * jnp.eye(p, dtype=dt)) * weight


def _ridge(s_tpp):
    """``S + (eps tr(S) / p + sqrt(tiny)) I``: a singular block (no data, no prior) gives 0 gains."""
    p = s_tpp.shape[-1]
    dt = s_tpp.dtype
    level = jnp.trace(s_tpp, axis1=-2, axis2=-1)[..., None, None] / p
    ridge = float(jnp.finfo(dt).eps) * level + float(jnp.finfo(dt).tiny) ** 0.5
    return s_tpp + ridge * jnp.eye(p, dtype=dt)


def learn_impedance(q_ktp, u_ktr, *, dt, qd_ktp=None, sigma=1.0, kp0, kv0, w_p=0.1, w_v=10.0,
                    w_u=1.0, clip="psd") -> ImpedanceResult:
    r"""Time-varying gains from ``D`` time-aligned demonstrations (see module docstring).

    Args:
      q_ktp: ``(D, T, p)`` aligned (warped) positions, metres.
      u_ktr: ``(D, T, r)`` aligned forces, newtons.
      dt: time step in seconds.
      qd_ktp: ``(D, T, p)`` velocities (default: finite differences of ``q``).
      sigma: temporal window in seconds (paper: 1 s); 0 for per-step.
      kp0: ``(r, p)`` prior position gain (N/m), e.g. the robot's PD gains.
      kv0: ``(r, p)`` prior velocity gain (N s/m).
      w_p, w_v, w_u: prior weights (paper: ``w_p = 0.1``, ``w_v = 10``).
      clip: ``"psd"`` (requires ``r == p``) or ``"none"``.

    Returns:
      :class:`ImpedanceResult`.
    """
    from tpsn_jax._src import validate

    q = validate.array(q_ktp, "q_ktp", ndim=3)
    u = validate.array(u_ktr, "u_ktr", ndim=3, dtype=q.dtype)
    if q.shape[:2] != u.shape[:2]:
        raise ValueError(f"q_ktp (D, T, p) and u_ktr (D, T, r) must share D and T, got "
                         f"{q.shape} and {u.shape}")
    if clip not in ("psd", "none"):
        raise ValueError(f"clip must be 'psd' or 'none', got {clip!r}")
    if 0 in q.shape or 0 in u.shape:
        raise ValueError(f"q_ktp (D, T, p) and u_ktr (D, T, r) must be non-empty (D, T, p, r "
                         f">= 1), got {q.shape} and {u.shape}")
    n_demo, _, p = q.shape
    r = u.shape[-1]
    if clip == "psd" and r != p:
        raise ValueError(f"clip='psd' needs square gains (r == p), got r={r}, p={p}")
    if q.shape[1] < 2 and qd_ktp is None:
        raise ValueError(f"q_ktp needs T >= 2 steps to difference velocities, got {q.shape}")
    dt = validate.positive_scalar(dt, "dt", q.dtype)
    sigma = validate.scalar(sigma, "sigma", q.dtype, allow_zero=True)
    for value, name in ((w_p, "w_p"), (w_v, "w_v"), (w_u, "w_u")):
        validate.scalar(value, name, q.dtype, allow_zero=True)
    if qd_ktp is None:
        qd = finite_difference_velocity(q, dt)
        # the range rule applied to the derived velocities (tiny dt, large steps)
        validate._check_finite(qd, "the velocities (q_ktp differences / dt)", q.dtype)
    else:
        qd = validate.array(qd_ktp, "qd_ktp", shape=q.shape, dtype=q.dtype)
    kp0 = validate.array(kp0, "kp0", shape=(r, p), dtype=q.dtype)
    kv0 = validate.array(kv0, "kv0", shape=(r, p), dtype=q.dtype)
    z = jnp.concatenate([q, qd, u], axis=-1)
    big_p = z.shape[-1]
    mean_tP, cov_hat = windowed_covariance(z, dt, sigma)

    psi_qq = _prior_block(_global_cov(q), w_p)
    psi_vv = _prior_block(_global_cov(qd), w_v)
    psi_uq = -mm(kp0, psi_qq)
    psi_uv = -mm(kv0, psi_vv)
    psi_uu = mm(mm(kp0, psi_qq), kp0.T) + mm(mm(kv0, psi_vv), kv0.T) + _global_cov(u) * w_u
    zero_pp = jnp.zeros((p, p), q.dtype)
    psi = jnp.block([[psi_qq, zero_pp, psi_uq.T], [zero_pp, psi_vv, psi_uv.T],
                     [psi_uq, psi_uv, psi_uu]])
    nu = big_p + 2
    cov = (n_demo * cov_hat + psi[None]) / (nu + n_demo + big_p + 1)

    s_qq = cov[:, :p, :p]
    s_vv = cov[:, p:2 * p, p:2 * p]
    s_uq = cov[:, 2 * p:, :p]
    s_uv = cov[:, 2 * p:, p:2 * p]
    # K = -S_uq S_qq^{-1}  <=>  K^T = -S_qq^{-1} S_qu (S_qq symmetric)
    kp = -jnp.swapaxes(jnp.linalg.solve(_ridge(s_qq), jnp.swapaxes(s_uq, -1, -2)), -1, -2)
    kv = -jnp.swapaxes(jnp.linalg.solve(_ridge(s_vv), jnp.swapaxes(s_uv, -1, -2)), -1, -2)
    if clip == "psd":
        kp, kv = psd_clip(kp), psd_clip(kv)
    return ImpedanceResult(mean_tP[:, :p], mean_tP[:, p:2 * p], mean_tP[:, 2 * p:], kp, kv, cov)


def joint_space_gains(jac_trj, k_trr, k_pd_jj):
    """``K^theta_t = J_t^T K_t J_t + K_pd``: ``(T, r, j), (T, r, r), (j, j) -> (T, j, j)``."""
    from tpsn_jax._src import validate

    jac_trj = validate.array(jac_trj, "jac_trj", ndim=3)
    t, r, j = jac_trj.shape
    k_trr = validate.array(k_trr, "k_trr", shape=(t, r, r), dtype=jac_trj.dtype)
    k_pd_jj = validate.array(k_pd_jj, "k_pd_jj", shape=(j, j), dtype=jac_trj.dtype)
    return einsum("tri,trs,tsj->tij", jac_trj, k_trr, jac_trj) + k_pd_jj


def impedance_torque(kp_theta, kv_theta, theta_des, thetad_des, theta_obs, thetad_obs, jac_rj,
                     u_ff_r):
    """Joint torque ``K_p^theta (theta_des - theta) + K_v^theta (thetad_des - thetad) + J^T u``.

    Shapes: gains ``(j, j)``, joint vectors ``(j,)``, ``jac_rj`` ``(r, j)``,
    ``u_ff_r`` ``(r,)`` (N and N m); returns ``(j,)`` (N m).
    """
    from tpsn_jax._src import validate

    kp_theta = validate.array(kp_theta, "kp_theta", ndim=2)
    j = kp_theta.shape[-1]
    dt = kp_theta.dtype
    kv_theta = validate.array(kv_theta, "kv_theta", shape=(j, j), dtype=dt)
    theta_des, thetad_des, theta_obs, thetad_obs = (
        validate.array(v, n, shape=(j,), dtype=dt) for v, n in (
            (theta_des, "theta_des"), (thetad_des, "thetad_des"), (theta_obs, "theta_obs"),
            (thetad_obs, "thetad_obs")))
    jac_rj = validate.array(jac_rj, "jac_rj", ndim=2, dtype=dt)
    if jac_rj.shape[1] != j:
        raise ValueError(f"jac_rj must be (r, {j}) like kp_theta, got {tuple(jac_rj.shape)}")
    u_ff_r = validate.array(u_ff_r, "u_ff_r", shape=(jac_rj.shape[0],), dtype=dt)
    return (mm(kp_theta, theta_des - theta_obs) + mm(kv_theta, thetad_des - thetad_obs)
            + mm(jac_rj.T, u_ff_r))
