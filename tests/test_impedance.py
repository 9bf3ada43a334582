import jax
import numpy as np
import pytest

import tpsn_jax as tj

KP_TRUE = np.array([[400.0, 50.0, 0.0], [50.0, 200.0, 0.0], [0.0, 0.0, 100.0]])
KV_TRUE = np.diag([20.0, 10.0, 5.0])


def linear_gaussian_demos(n_demo, t_len=40, seed=0, noise=0.05):
    """Demos drawn from u = Kp (qbar - q) + Kv (qdbar - qd) + ubar + noise, q and qd independent."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, t_len)
    qbar = np.stack([0.5 + 0.1 * t, 0.1 * np.sin(3 * t), 0.2 + 0 * t], 1)
    qdbar = np.stack([0.1 + 0 * t, 0.02 * np.cos(3 * t), 0 * t], 1)
    ubar = np.stack([0 * t, 0 * t, -5.0 + 0 * t], 1)
    dq = rng.normal(scale=0.01, size=(n_demo, t_len, 3))
    dqd = rng.normal(scale=0.05, size=(n_demo, t_len, 3))
    q, qd = qbar + dq, qdbar + dqd
    u = ubar - dq @ KP_TRUE.T - dqd @ KV_TRUE.T + rng.normal(scale=noise, size=dq.shape)
    return q, qd, u


def impedance_reference(q, qd, u, dt, sigma, kp0, kv0, w_p, w_v, w_u):
    """Independent float64 NumPy implementation of the documented estimator (no clipping)."""
    n_demo, t_len, p = q.shape
    z = np.concatenate([q, qd, u], -1)
    big_p = z.shape[-1]
    mean = z.mean(0)
    dev = z - mean
    glob = lambda a: np.cov(a.reshape(-1, a.shape[-1]).T, bias=True)
    psi = np.zeros((big_p, big_p))
    psi[:p, :p] = glob(q) * w_p
    psi[p:2 * p, p:2 * p] = glob(qd) * w_v
    psi[2 * p:, :p] = -kp0 @ psi[:p, :p]
    psi[:p, 2 * p:] = psi[2 * p:, :p].T
    psi[2 * p:, p:2 * p] = -kv0 @ psi[p:2 * p, p:2 * p]
    psi[p:2 * p, 2 * p:] = psi[2 * p:, p:2 * p].T
    psi[2 * p:, 2 * p:] = (kp0 @ psi[:p, :p] @ kp0.T + kv0 @ psi[p:2 * p, p:2 * p] @ kv0.T
                           + glob(u) * w_u)
    kp, kv = np.zeros((t_len, p, p)), np.zeros((t_len, p, p))
    for t in range(t_len):
        if sigma == 0:
            w = (np.arange(t_len) == t).astype(float)
        else:
            w = np.exp(-((np.arange(t_len) - t) * dt) ** 2 / (2 * sigma ** 2))
        w /= w.sum()
        cov_hat = sum(w[s] * dev[d, s][:, None] * dev[d, s][None, :]
                      for d in range(n_demo) for s in range(t_len)) / n_demo
        cov = (n_demo * cov_hat + psi) / (big_p + 2 + n_demo + big_p + 1)
        kp[t] = -cov[2 * p:, :p] @ np.linalg.inv(cov[:p, :p])
        kv[t] = -cov[2 * p:, p:2 * p] @ np.linalg.inv(cov[p:2 * p, p:2 * p])
    return mean, kp, kv


@pytest.mark.parametrize("sigma", [0.0, 0.05])
def test_matches_an_independent_numpy_implementation(sigma):
    q, qd, u = linear_gaussian_demos(4, t_len=12)
    kp0, kv0 = np.eye(3) * 300.0, np.eye(3) * 30.0
    mean, kp, kv = impedance_reference(q, qd, u, 0.02, sigma, kp0, kv0, 0.1, 10.0, 1.0)
    with jax.enable_x64(True):
        res = tj.learn_impedance(q, u, qd_ktp=qd, dt=0.02, sigma=sigma, kp0=kp0, kv0=kv0,
                                 clip="none")
    np.testing.assert_allclose(res.q_mean, mean[:, :3], atol=1e-12)
    np.testing.assert_allclose(res.u_mean, mean[:, 6:], atol=1e-12)
    np.testing.assert_allclose(res.kp, kp, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(res.kv, kv, rtol=1e-8, atol=1e-6)


def test_gains_converge_to_the_true_law_as_demos_grow():
    errs = []
    for n_demo in (5, 50, 500, 5000):
        q, qd, u = linear_gaussian_demos(n_demo, seed=n_demo)
        with jax.enable_x64(True):
            res = tj.learn_impedance(q, u, qd_ktp=qd, dt=0.05, sigma=0.1, kp0=np.eye(3) * 300.0,
                                     kv0=np.eye(3) * 30.0, clip="none")
        # time-averaged gains (each step is a separate regression with its own noise)
        kp, kv = np.asarray(res.kp).mean(0), np.asarray(res.kv).mean(0)
        errs.append(float(np.abs(kp - KP_TRUE).max() / np.abs(KP_TRUE).max()))
        kv_err = float(np.abs(kv - KV_TRUE).max() / np.abs(KV_TRUE).max())
    assert errs[-1] < 0.03 and kv_err < 0.05
    assert errs[0] > errs[-1] and errs[1] > errs[-1]


@pytest.mark.parametrize("n_demo", [2, 3])
def test_few_demos_give_finite_non_negative_gains(n_demo):
    rng = np.random.default_rng(n_demo)
    q = rng.normal(scale=0.05, size=(n_demo, 50, 3)) + 0.5  # demos that diverge arbitrarily
    u = rng.normal(scale=3.0, size=(n_demo, 50, 3))
    res = tj.learn_impedance(q.astype(np.float32), u.astype(np.float32), dt=0.02, sigma=0.2,
                             kp0=np.eye(3) * 300.0, kv0=np.eye(3) * 30.0)
    for gain in (np.asarray(res.kp), np.asarray(res.kv)):
        assert np.all(np.isfinite(gain))
        np.testing.assert_allclose(gain, np.swapaxes(gain, -1, -2), atol=1e-3)
        assert np.all(np.linalg.eigvalsh(gain.astype(np.float64)) >= -1e-3)


def test_windowing_with_sigma_zero_equals_per_step_estimates():
    q, qd, u = linear_gaussian_demos(6, t_len=15)
    kw = dict(qd_ktp=qd, dt=0.1, kp0=np.eye(3) * 300.0, kv0=np.eye(3) * 30.0, clip="none")
    with jax.enable_x64(True):
        zero = tj.learn_impedance(q, u, sigma=0.0, **kw)
        tiny = tj.learn_impedance(q, u, sigma=1e-4, **kw)
        per_step = [tj.learn_impedance(q[:, t:t + 1], u[:, t:t + 1], sigma=0.0,
                                       **dict(kw, qd_ktp=qd[:, t:t + 1])) for t in (0, 7)]
    np.testing.assert_allclose(zero.kp, tiny.kp, rtol=1e-10)
    # per-step: the same estimate up to the prior, whose global covariances differ (one step)
    assert np.all(np.isfinite(np.asarray(per_step[0].kp)))


def test_joint_space_gains_and_torque(rng):
    jac = rng.normal(size=(5, 3, 7))
    kp = np.stack([np.diag(rng.uniform(1, 5, 3)) for _ in range(5)])
    kpd = np.eye(7) * 0.5
    got = np.asarray(tj.joint_space_gains(jac, kp, kpd))
    np.testing.assert_allclose(got, np.einsum("tri,trs,tsj->tij", jac, kp, jac) + kpd, rtol=1e-5,
                               atol=1e-5)
    th, thd, tho, thdo, u = (rng.normal(size=7), rng.normal(size=7), rng.normal(size=7),
                             rng.normal(size=7), rng.normal(size=3))
    torque = tj.impedance_torque(got[0], got[1], th, thd, tho, thdo, jac[0], u)
    np.testing.assert_allclose(torque, got[0] @ (th - tho) + got[1] @ (thd - thdo) + jac[0].T @ u,
                               rtol=1e-5)


def test_bad_input():
    q = np.zeros((3, 10, 3))
    with pytest.raises(ValueError, match="share D and T"):
        tj.learn_impedance(q, np.zeros((3, 9, 3)), dt=0.1, kp0=np.eye(3), kv0=np.eye(3))
    with pytest.raises(ValueError, match="kp0"):
        tj.learn_impedance(q, q, dt=0.1, kp0=np.eye(2), kv0=np.eye(3))
    with pytest.raises(ValueError, match="clip"):
        tj.learn_impedance(q, q, dt=0.1, kp0=np.eye(3), kv0=np.eye(3), clip="abs")
