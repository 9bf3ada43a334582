import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
import reference


def _problem(rng, n=9, m=7, temp=0.05):
    x, y = rng.uniform(size=(n, 2)), rng.uniform(size=(m, 2))
    d2 = ((x[:, None] - y[None]) ** 2).sum(-1)
    return -d2 / (2 * temp)


@pytest.mark.parametrize("n_iter", [1, 3, 10])
def test_matches_plain_numpy_loop_in_float64(n_iter, rng):
    log_p = _problem(rng)
    rp, cp = rng.uniform(0.05, 0.2, 9), rng.uniform(0.05, 0.2, 7)
    want, _ = reference.balance_outliers(np.exp(log_p), n_iter, rp, cp, 0.05)
    with jax.enable_x64(True):
        got = tj.outlier_sinkhorn(log_p, row_prior=rp, col_prior=cp, outlier_frac=0.05,
                                  n_iter=n_iter)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-14)


def test_scalar_priors_and_float32(rng):
    log_p = _problem(rng)
    want, _ = reference.balance_outliers(np.exp(log_p), 10, 0.1 * np.ones(9), 0.1 * np.ones(7),
                                         0.01)
    got = tj.outlier_sinkhorn(log_p.astype(np.float32), row_prior=0.1, col_prior=0.1,
                              outlier_frac=0.01)
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


def test_rows_are_exact_after_the_last_sweep(rng):
    log_p = _problem(rng)
    with jax.enable_x64(True):
        from tpsn_jax._src.assign import outlier_sinkhorn_full
        res = outlier_sinkhorn_full(jnp.asarray(log_p), jnp.full(9, 0.1), jnp.full(7, 0.1),
                                    jnp.asarray(0.01), 10, jnp.ones(9, bool), jnp.ones(7, bool))
        rows = np.asarray(res.corr_nm.sum(1) + res.row_outlier_n)
    np.testing.assert_allclose(rows, 1.0, rtol=0, atol=1e-13)
    assert float(res.col_error) > 0  # columns are only approximately balanced


def test_extreme_logits_stay_finite_and_match_float64(rng):
    # temperature 1e-6 m^2: true partners at logit ~ -3, all others below -1e3, where
    # exp underflows in float32 (and products of scalings could overflow)
    x = rng.uniform(size=(9, 2))
    y = x[:7] + rng.normal(scale=2e-3, size=(7, 2))
    log_p = -((x[:, None] - y[None]) ** 2).sum(-1) / 2e-6
    assert np.mean(np.exp(log_p.astype(np.float32)) == 0) > 0.8
    got = np.asarray(tj.outlier_sinkhorn(log_p.astype(np.float32), row_prior=0.1, col_prior=0.1,
                                         outlier_frac=0.01))
    assert np.all(np.isfinite(got))
    assert np.all(np.diag(got[:7]) > 0.5)  # partners keep the mass
    with jax.enable_x64(True):
        want = tj.outlier_sinkhorn(log_p, row_prior=0.1, col_prior=0.1, outlier_frac=0.01)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_padding_is_exactly_zero_and_invisible(rng):
    log_p = _problem(rng)
    rp, cp = rng.uniform(0.05, 0.2, 9), rng.uniform(0.05, 0.2, 7)
    pad_log_p = np.full((12, 10), 3.0)
    pad_log_p[:9, :7] = log_p
    row_mask = np.arange(12) < 9
    col_mask = np.arange(10) < 7
    with jax.enable_x64(True):
        plain = tj.outlier_sinkhorn(log_p, row_prior=rp, col_prior=cp, outlier_frac=0.05)
        padded = tj.outlier_sinkhorn(pad_log_p, row_prior=np.r_[rp, 9, 9, 9],
                                     col_prior=np.r_[cp, 9, 9, 9], outlier_frac=0.05,
                                     row_mask=row_mask, col_mask=col_mask)
    assert np.all(np.asarray(padded)[9:] == 0) and np.all(np.asarray(padded)[:, 7:] == 0)
    np.testing.assert_allclose(padded[:9, :7], plain, rtol=1e-13, atol=1e-15)


def test_bad_input():
    with pytest.raises(ValueError, match="log_p"):
        tj.outlier_sinkhorn(np.zeros(3), row_prior=0.1, col_prior=0.1, outlier_frac=0.1)
    with pytest.raises(ValueError, match="row_prior"):
        tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=np.ones(2), col_prior=0.1,
                            outlier_frac=0.1)
    with pytest.raises(ValueError, match="outlier_frac"):
        tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=0.1, col_prior=0.1, outlier_frac=0.0)
    with pytest.raises(ValueError, match="n_iter"):
        tj.outlier_sinkhorn(np.zeros((3, 2)), row_prior=0.1, col_prior=0.1, outlier_frac=0.1,
                            n_iter=0)
