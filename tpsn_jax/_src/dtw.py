r"""Dynamic time warping of trajectories, hard and soft, as fixed-shape JAX programs.

The accumulated cost

.. math:: D_{ij} = C_{ij} + \min(D_{i-1,j},\; D_{i,j-1},\; D_{i-1,j-1}),
          \qquad D_{00} = C_{00},

is computed along anti-diagonals (``T1 + T2 - 1`` vectorised steps), so the
cost is ``O(T1 T2)`` work, ``O(T1 + T2)`` sequential steps and
``O(T1 (T1 + T2))`` memory for the stored choices.  Sequences may be padded:
``len_a``/``len_b`` give the valid lengths, and the alignment ends at
``(len_a - 1, len_b - 1)``.  An optional Sakoe-Chiba band keeps
``|i / len_a - j / len_b| <= band`` (as a fraction of the sequence, so it
scales to unequal lengths); cells outside are forbidden.

Soft-DTW replaces the ``min`` by ``softmin_gamma(x) = -gamma log sum exp(-x / gamma)``
(the same temperature-scaled softmin as the soft assignments), which is
differentiable; as ``gamma -> 0`` it tends to DTW.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import validate
from tpsn_jax._src.linalg import softmin


class DTWResult(NamedTuple):
    """Hard DTW alignment (fixed shapes, usable under ``jit``).

    Attributes:
      cost: total accumulated cost ``D[len_a - 1, len_b - 1]``.
      path_a: ``(T1 + T2 - 1,)`` indices into sequence a, start to end,
        padded after ``length`` with the last cell.
      path_b: ``(T1 + T2 - 1,)`` indices into sequence b, same layout.
      length: number of valid path cells.
    """

    cost: jax.Array
    path_a: jax.Array
    path_b: jax.Array
    length: jax.Array


def trajectory_cost_matrix(a: dict, b: dict, weights: Optional[dict] = None) -> jax.Array:
    r"""Pairwise cost between two trajectories from weighted feature differences.

    ``cost[i, j] = sum_k w_k |a_k[i] - b_k[j]|`` over the features present in
    both (the reference's multi-demo alignment: position, rotation, velocity,
    force, torque).  Rotations use the chordal distance ``|R_i - R_j|_F``.
    The norms have zero derivative at 0 (safe square roots).

    Args:
      a, b: dicts of arrays with leading time axes ``(T1, ...)``/``(T2, ...)``,
        keys among ``"position"``, ``"rotation"`` (``(T, 3, 3)``),
        ``"velocity"``, ``"force"``, ``"torque"`` (``(T, 3)``), or any other
        name (compared the same way).
      weights: dict of non-negative weights per key (default: the
        reference's ``position 1, rotation 0.1, velocity 1, force 1, torque 1``;
        unknown keys weigh 1).

    Returns:
      ``(T1, T2)`` cost matrix.
    """
    if not isinstance(a, dict) or not isinstance(b, dict):
        raise TypeError(f"a and b must be dicts of feature arrays, got {type(a).__name__} and "
                        f"{type(b).__name__}")
    if weights is not None and not isinstance(weights, dict):
        raise TypeError(f"weights must be a dict of per-feature weights, got "
                        f"{type(weights).__name__}")
    defaults = dict(position=1.0, rotation=0.1, velocity=1.0, force=1.0, torque=1.0)
    weights = dict(defaults, **(weights or {}))
    total = None
    keys = sorted(set(a) & set(b))
    checked = {}
    for key in keys:
        xa = validate.array(a[key], f"a[{key!r}]")
        xb = validate.array(b[key], f"b[{key!r}]", dtype=xa.dtype)
        if xa.ndim < 1 or xb.ndim < 1 or 0 in (xa.shape[0], xb.shape[0]):
            raise ValueError(f"a[{key!r}] and b[{key!r}] need a non-empty leading time axis, got "
                             f"{tuple(xa.shape)} and {tuple(xb.shape)}")
        if xa.shape[1:] != xb.shape[1:]:
            raise ValueError(f"a[{key!r}] and b[{key!r}] must have the same feature shape, got "
                             f"{tuple(xa.shape)} and {tuple(xb.shape)}")
        w = validate.scalar(weights.get(key, 1.0), f"weights[{key!r}]", xa.dtype, allow_zero=True)
        checked[key] = (xa, xb, w)
    if checked:
        t1s = {v[0].shape[0] for v in checked.values()}
        t2s = {v[1].shape[0] for v in checked.values()}
        if len(t1s) > 1 or len(t2s) > 1:
            raise ValueError(f"the features of a (and of b) must share one time length, got "
                             f"{sorted(t1s)} and {sorted(t2s)}")
        xa0, xb0, _ = checked[keys[0]]
        width = sum(int(np.prod(v[0].shape[1:])) for v in checked.values())
        validate.dense_memory(
            3.0 * xa0.shape[0] * xb0.shape[0] * max(width, 1) * xa0.dtype.itemsize,
            f"trajectory_cost_matrix of {xa0.shape[0]} x {xb0.shape[0]} steps",
            "subsample the trajectories in time")
    for key in keys:
        xa, xb, w = checked[key]
        fa = xa.reshape(xa.shape[0], -1)
        fb = xb.reshape(xb.shape[0], -1)
        diff = fa[:, None, :] - fb[None, :, :]
        d2 = jnp.sum(diff * diff, axis=-1)
        pos = d2 > 0
        dist = jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, jnp.ones_like(d2))), jnp.zeros_like(d2))
        term = w * dist
        total = term if total is None else total + term
    if total is None:
        raise ValueError(f"a and b share no feature: {sorted(a)} vs {sorted(b)}")
    return total


def _band_mask(t1, t2, len_a, len_b, band):
    i = jnp.arange(t1)[:, None]
    j = jnp.arange(t2)[None, :]
    valid = (i < len_a) & (j < len_b)
    if band is None:
        return valid
    fa = i / jnp.maximum(len_a - 1, 1)
    fb = j / jnp.maximum(len_b - 1, 1)
    return valid & (jnp.abs(fa - fb) <= band)


def _skew(cost_ab, fill):
    """``(T1, T2) -> (T1 + T2 - 1, T1)``: row k holds the anti-diagonal i + j = k, by i."""
    t1, t2 = cost_ab.shape
    k = jnp.arange(t1 + t2 - 1)[:, None]
    i = jnp.arange(t1)[None, :]
    j = k - i
    ok = (j >= 0) & (j < t2)
    vals = cost_ab[i, jnp.clip(j, 0, t2 - 1)]
    return jnp.where(ok, vals, fill)


def _accumulate(cost_ab, allowed, combine):
    """Anti-diagonal recursion; ``combine(left, up, diag) -> (value, choice)``."""
    t1, t2 = cost_ab.shape
    dt = cost_ab.dtype
    big = jnp.asarray(jnp.inf, dt)
    c_ki = _skew(jnp.where(allowed, cost_ab, big), big)
    inf_i = jnp.full((t1,), big)

    def step(carry, inputs):
        prev1, prev2 = carry  # diagonals k-1 and k-2
        c_i, k = inputs
        up = jnp.concatenate([inf_i[:1], prev1[:-1]])  # (i-1, j) on diagonal k-1
        left = prev1  # (i, j-1) on diagonal k-1
        diag = jnp.concatenate([inf_i[:1], prev2[:-1]])  # (i-1, j-1) on diagonal k-2
        best, choice = combine(left, up, diag)
        first = (k == 0) & (jnp.arange(t1) == 0)
        cur = jnp.where(first, c_i, c_i + best)
        cur = jnp.where(jnp.isfinite(c_i), cur, big)
        return (cur, prev1), (cur, choice)

    ks = jnp.arange(t1 + t2 - 1)
    _, (acc_ki, choice_ki) = jax.lax.scan(step, (inf_i, inf_i), (c_ki, ks))
    return acc_ki, choice_ki


def _hard_combine(left, up, diag):
    stacked = jnp.stack([diag, up, left])  # choice 0: diagonal, 1: up (i-1), 2: left (j-1)
    choice = jnp.argmin(stacked, axis=0).astype(jnp.int8)
    return jnp.min(stacked, axis=0), choice


def _check_cost(cost_ab):
    cost = validate.array(cost_ab, "cost_ab", ndim=2, nonnegative=True)
    if 0 in cost.shape:
        raise ValueError(f"cost_ab must be a non-empty (T1, T2) array, got {tuple(cost.shape)}")
    t1, t2 = cost.shape
    # skewed costs, accumulated costs (T1 + T2 - 1, T1) and the int8 choices
    validate.dense_memory((t1 + t2) * t1 * (2.0 * cost.dtype.itemsize + 1),
                          f"DTW of {t1} x {t2} steps",
                          "subsample the sequences in time")
    return cost


def _check_band_feasible(t1, t2, len_a, len_b, band) -> None:
    """Raises if the band leaves no monotone path from (0, 0) to the end cell."""
    if band is None or not (validate.is_concrete(len_a) and validate.is_concrete(len_b)):
        return
    la, lb = int(len_a), int(len_b)
    ok = np.asarray(_band_mask(t1, t2, len_a, len_b, band))[:la, :lb]
    rows = ok.any(axis=1)
    lo = np.where(rows, ok.argmax(axis=1), lb)
    hi = np.where(rows, lb - 1 - ok[:, ::-1].argmax(axis=1), -1)
    # cells of a row form an interval; the next row must start at most one column later
    gaps = np.flatnonzero(~rows) if not rows.all() else np.flatnonzero(lo[1:] > hi[:-1] + 1)
    if gaps.size or not ok[0, 0] or not ok[-1, -1]:
        need = 1.0 / max(min(la, lb) - 1, 1)
        raise ValueError(f"band={band} leaves no warping path between sequences of {la} and "
                         f"{lb} steps (near step {int(gaps[0]) if gaps.size else 0}); use a "
                         f"wider band (about >= {need:.3g} for these lengths) or None")


def dtw(cost_ab, *, len_a=None, len_b=None, band=None) -> DTWResult:
    """Hard dynamic time warping on a cost matrix.

    Args:
      cost_ab: ``(T1, T2)`` non-negative pairwise costs (see
        :func:`trajectory_cost_matrix`).
      len_a, len_b: valid lengths (default ``T1``, ``T2``); may be traced.
      band: Sakoe-Chiba half-width as a fraction of the sequences (static
        None or a value in (0, 1]).

    Returns:
      :class:`DTWResult` with the optimal cost and path.

    >>> import numpy as np
    >>> a = np.stack([np.linspace(0.0, 0.4, 5), np.zeros(5)], axis=1)  # (5, 2) path (m)
    >>> b = np.repeat(a, 2, axis=0)                                    # the same path, half speed
    >>> res = dtw(trajectory_cost_matrix({"position": a}, {"position": b}))
    >>> float(res.cost), int(res.length)
    (0.0, 10)
    >>> np.asarray(res.path_a[:10]).tolist()                           # each of a's steps twice
    [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    """
    cost_ab = _check_cost(cost_ab)
    t1, t2 = cost_ab.shape
    len_a = validate.length(len_a, t1, "len_a")
    len_b = validate.length(len_b, t2, "len_b")
    band = validate.band(band)
    _check_band_feasible(t1, t2, len_a, len_b, band)
    # one compiled program: op by op, the skewing's index arrays and copies would need about
    # three times the memory validate.dense_memory budgets (the fused program needs exactly it)
    return _dtw_jit(cost_ab, jnp.asarray(len_a, jnp.int32), jnp.asarray(len_b, jnp.int32),
                    band)


def _dtw_core(cost_ab, len_a, len_b, band) -> DTWResult:
    t1, t2 = cost_ab.shape
    allowed = _band_mask(t1, t2, len_a, len_b, band)
    acc_ki, choice_ki = _accumulate(cost_ab, allowed, _hard_combine)
    end_i, end_j = len_a - 1, len_b - 1
    total = acc_ki[end_i + end_j, end_i]

    def back(carry, _):
        i, j, done = carry
        c = choice_ki[i + j, i]
        at_start = (i == 0) & (j == 0)
        ni = jnp.where(at_start | (c == 2), i, i - 1)
        nj = jnp.where(at_start | (c == 1), j, j - 1)
        new_done = done | at_start
        return (jnp.where(done, i, ni), jnp.where(done, j, nj), new_done), (i, j, done)

    steps = t1 + t2 - 1
    _, (bi, bj, bdone) = jax.lax.scan(back, (jnp.asarray(end_i), jnp.asarray(end_j),
                                             jnp.asarray(False)), None, length=steps)
    length = jnp.sum(~bdone)
    idx = jnp.clip(length - 1 - jnp.arange(steps), 0, steps - 1)
    last = jnp.arange(steps) >= length
    path_a = jnp.where(last, end_i, bi[idx])
    path_b = jnp.where(last, end_j, bj[idx])
    return DTWResult(total, path_a, path_b, length)


def soft_dtw(cost_ab, gamma, *, len_a=None, len_b=None, band=None) -> jax.Array:
    """Soft-DTW value (differentiable in ``cost_ab`` and ``gamma``).

    Args:
      cost_ab: ``(T1, T2)`` costs.
      gamma: temperature ``> 0``; ``gamma -> 0`` recovers :func:`dtw`'s cost.
      len_a, len_b, band: as in :func:`dtw`.

    Returns:
      Scalar soft accumulated cost.
    """
    cost_ab = _check_cost(cost_ab)
    t1, t2 = cost_ab.shape
    len_a = validate.length(len_a, t1, "len_a")
    len_b = validate.length(len_b, t2, "len_b")
    band = validate.band(band)
    _check_band_feasible(t1, t2, len_a, len_b, band)
    gamma = _check_gamma(gamma, cost_ab.dtype, t1 + t2)
    return _soft_dtw_jit(cost_ab, gamma, jnp.asarray(len_a, jnp.int32),
                         jnp.asarray(len_b, jnp.int32), band)


def _check_gamma(gamma, dtype, steps: int):
    """``gamma > 0`` from the range rule's floor (``cost / gamma`` must not overflow) up to
    what the accumulation can represent: each of the ``T1 + T2 - 1`` anti-diagonals adds at
    most ``gamma log 3`` below the hard minimum, so ``gamma <= max / (8 (T1 + T2))``."""
    arr = validate._as_array(gamma, "gamma")
    if arr.ndim != 0:
        raise ValueError(f"gamma must be a scalar, got shape {tuple(arr.shape)}")
    validate.float_dtype(arr, "gamma")
    out = jnp.asarray(arr, dtype)
    if validate.is_concrete(out):
        v = float(np.asarray(arr, np.float64))
        if not np.isfinite(v):
            raise ValueError(f"gamma must be finite, got {v}")
        if v <= 0:
            raise ValueError(f"gamma must be > 0, got {v}")
        _, floor = validate.safe_range(dtype)
        top = float(jnp.finfo(dtype).max) / (8.0 * steps)
        if v < floor:
            raise ValueError(f"gamma={v:.3g} is below the floor {floor:.0e} of "
                             f"{jnp.dtype(dtype).name} (cost / gamma would overflow)")
        if v > top:
            raise ValueError(f"gamma={v:.3g} is above {top:.3g}, the largest value whose soft "
                             f"minimum over {steps} steps {jnp.dtype(dtype).name} can represent")
    return out


def _soft_dtw_core(cost_ab, gamma, len_a, len_b, band):
    t1, t2 = cost_ab.shape
    allowed = _band_mask(t1, t2, len_a, len_b, band)

    def combine(left, up, diag):
        stacked = jnp.stack([diag, up, left])
        return softmin(stacked, gamma, axis=0), jnp.zeros(left.shape, jnp.int8)

    acc_ki, _ = _accumulate(cost_ab, allowed, combine)
    return acc_ki[len_a - 1 + len_b - 1, len_a - 1]


_dtw_jit = jax.jit(_dtw_core, static_argnames=("band",))
_soft_dtw_jit = jax.jit(_soft_dtw_core, static_argnames=("band",))


def alignment_index(result: DTWResult, t_ref: int) -> jax.Array:
    """For each step ``i`` of sequence a (the reference), the matched index of b.

    Where several cells of the path share ``i``, the first matched ``j`` is
    used.  Returns ``(T1,)`` indices (steps past ``len_a`` repeat the last).
    """
    steps = result.path_a.shape[0]
    valid = jnp.arange(steps) < result.length
    big = jnp.iinfo(jnp.int32).max
    # first j for each i: min over path cells with that i
    hits = (result.path_a[None, :] == jnp.arange(t_ref)[:, None]) & valid[None, :]
    first = jnp.min(jnp.where(hits, result.path_b[None, :].astype(jnp.int32), big), axis=1)
    last_b = result.path_b[jnp.maximum(result.length - 1, 0)]
    return jnp.where(first == big, last_b, first)
