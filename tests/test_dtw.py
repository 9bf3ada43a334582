import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import tpsn_jax as tj


def dtw_reference(cost, len_a=None, len_b=None, band=None):
    """Plain dynamic programming with backtracking (ties: diagonal, then up, then left)."""
    len_a = cost.shape[0] if len_a is None else len_a
    len_b = cost.shape[1] if len_b is None else len_b
    acc = np.full((len_a, len_b), np.inf)
    for i in range(len_a):
        for j in range(len_b):
            if band is not None and abs(i / max(len_a - 1, 1) - j / max(len_b - 1, 1)) > band:
                continue
            if i == 0 and j == 0:
                acc[i, j] = cost[0, 0]
                continue
            prev = [acc[i - 1, j - 1] if i and j else np.inf, acc[i - 1, j] if i else np.inf,
                    acc[i, j - 1] if j else np.inf]
            acc[i, j] = cost[i, j] + min(prev)
    i, j = len_a - 1, len_b - 1
    path = [(i, j)]
    while (i, j) != (0, 0):
        cands = [((i - 1, j - 1), acc[i - 1, j - 1] if i and j else np.inf),
                 ((i - 1, j), acc[i - 1, j] if i else np.inf),
                 ((i, j - 1), acc[i, j - 1] if j else np.inf)]
        (i, j), _ = min(cands, key=lambda c: c[1])
        path.append((i, j))
    return acc[-1, -1], path[::-1]


@pytest.mark.parametrize("t1, t2, band", [(9, 7, None), (12, 15, None), (20, 20, 0.15),
                                          (1, 6, None), (6, 1, None), (18, 13, 0.3)])
def test_matches_numpy_dynamic_programming(t1, t2, band, rng):
    cost = rng.uniform(size=(t1, t2))
    want_cost, want_path = dtw_reference(cost, band=band)
    with jax.enable_x64(True):
        res = tj.dtw(cost, band=band)
    assert abs(float(res.cost) - want_cost) < 1e-12
    n = int(res.length)
    assert list(zip(np.asarray(res.path_a)[:n], np.asarray(res.path_b)[:n])) == want_path
    assert np.all(np.asarray(res.path_a)[n:] == t1 - 1) and np.all(np.asarray(res.path_b)[n:] == t2 - 1)


def test_padded_sequences_use_their_lengths(rng):
    cost = rng.uniform(size=(14, 16))
    want_cost, want_path = dtw_reference(cost[:10, :12])
    with jax.enable_x64(True):
        res = jax.jit(lambda c, la, lb: tj.dtw(c, len_a=la, len_b=lb))(cost, 10, 12)
    assert abs(float(res.cost) - want_cost) < 1e-12
    n = int(res.length)
    assert list(zip(np.asarray(res.path_a)[:n], np.asarray(res.path_b)[:n])) == want_path


def test_soft_dtw_tends_to_dtw_and_has_correct_gradients(rng):
    cost = rng.uniform(size=(8, 10))
    with jax.enable_x64(True):
        hard = float(tj.dtw(cost).cost)
        gaps = [abs(float(tj.soft_dtw(cost, g)) - hard) for g in (1.0, 0.1, 0.01, 1e-4)]
        assert gaps[-1] < 1e-3 and all(a > b for a, b in zip(gaps, gaps[1:]))
        check_grads(lambda c, g: tj.soft_dtw(c, g, band=0.5), (jnp.asarray(cost), 0.1), order=1,
                    modes=["rev", "fwd"], eps=1e-6, atol=1e-6, rtol=1e-6)
        grad = np.asarray(jax.grad(lambda c: tj.soft_dtw(c, 1e-3))(jnp.asarray(cost)))
    # as gamma -> 0 the gradient is the indicator of the optimal path
    res = tj.dtw(cost)
    on_path = np.zeros_like(cost)
    on_path[np.asarray(res.path_a)[: int(res.length)], np.asarray(res.path_b)[: int(res.length)]] = 1
    np.testing.assert_allclose(grad, on_path, atol=1e-3)


def test_trajectory_cost_and_alignment_recover_a_known_time_warp(rng):
    t = np.linspace(0, 1, 60)
    warp = np.clip(t ** 1.5, 0, 1)
    path = np.stack([np.sin(3 * t), np.cos(2 * t), t], 1)
    other = np.stack([np.sin(3 * warp), np.cos(2 * warp), warp], 1)
    cost = tj.trajectory_cost_matrix({"position": path}, {"position": other})
    res = tj.dtw(cost)
    idx = np.asarray(tj.alignment_index(res, 60))
    np.testing.assert_allclose(other[idx], path, atol=0.06)
    assert idx[0] == 0 and idx[-1] == 59 and np.all(np.diff(idx) >= 0)


def test_cost_matrix_weights_and_rotations(rng):
    a = dict(position=rng.normal(size=(4, 3)), rotation=np.tile(np.eye(3), (4, 1, 1)),
             force=rng.normal(size=(4, 3)))
    b = dict(position=rng.normal(size=(5, 3)), rotation=np.tile(np.eye(3), (5, 1, 1)),
             force=rng.normal(size=(5, 3)), torque=rng.normal(size=(5, 3)))
    got = np.asarray(tj.trajectory_cost_matrix(a, b, dict(force=2.0)))
    want = (np.linalg.norm(a["position"][:, None] - b["position"][None], axis=-1)
            + 2.0 * np.linalg.norm(a["force"][:, None] - b["force"][None], axis=-1))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    with pytest.raises(ValueError, match="share no feature"):
        tj.trajectory_cost_matrix(dict(position=a["position"]), dict(force=b["force"]))


def test_vmap_over_demos_equals_loop(rng):
    ref = rng.normal(size=(30, 3))
    demos = rng.normal(size=(4, 25, 3))
    fn = lambda d: tj.dtw(tj.trajectory_cost_matrix({"position": ref}, {"position": d}))
    batched = jax.jit(jax.vmap(fn))(demos)
    for k in range(4):
        single = fn(demos[k])
        for a, b in zip(batched, single):
            np.testing.assert_allclose(np.asarray(a)[k], np.asarray(b), rtol=1e-6)
