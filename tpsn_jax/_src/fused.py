r"""Fused GPU kernels (Pallas, Triton lowering) for bidirectional TPS-RPM.

The pure-JAX loop of :mod:`tpsn_jax._src.anneal` launches about a hundred small
kernels per annealing iteration on a GPU and re-reads every ``(n+1, m+1)``
matrix from device memory at each Sinkhorn sweep.  Here one Pallas program
instance handles one registration pair and keeps the pair's matrices in its
own registers (spilled by the compiler to the SM-local L1 where they do not
fit), so a sweep costs arithmetic, not memory traffic.

What is fused, and why
----------------------
* **E-step kernel** (:func:`estep_fused`, both M-step variants): distances of
  ``f(x)`` to ``y`` and of ``x`` to ``g(y)``, the bidirectional logits, the
  outlier Sinkhorn of :func:`tpsn_jax._src.assign.outlier_sinkhorn_full`
  (first sweep in the log domain, the rest as exp-domain matrix-vector
  products, the same recursion, masks and flushing rules), the correspondence
  and the virtual targets and weights of both directions
  (:func:`~tpsn_jax._src.anneal.forward_targets` or
  :func:`~tpsn_jax._src.anneal.uniform_targets`).  This is the part that
  re-reads the kernel matrix every sweep.
* **Exact M-step: a batched XLA solve between kernels.**  Its weighted system
  changes every iteration, so it needs a fresh ``(n+d+1)``-square
  factorisation per fit and iteration (about 70 % of the exact path's
  arithmetic).  The system is not symmetric (the rotation term couples it
  through ``Z R``, and weights can be exactly 0), so a Cholesky or a
  fixed-count CG needs a reformulation that squares or rescales the kernel
  matrix, and an in-kernel pivoted LU of a ``154 x 154`` matrix does not
  fit Triton's block model (no dynamic indexing of register tensors; not
  attempted).  :func:`tps_rpm_bij_fused` thus
  runs one fused E-step kernel plus the library's own LU solve
  (:func:`tpsn_jax._src.tps.solve_tps_system`) per iteration: the same
  system, solved the same way.
* **Uniform-weight M-step: the whole anneal in one kernel**
  (:func:`anneal_uniform_fused`).  With weights ``1/n`` the fit is a fixed
  affine map of the targets per iteration (``G_t y + h_t``,
  :func:`tpsn_jax._src.tps.tps_projection`, precomputed by
  ``prepare_demos(..., uniform_weights=True)``), so each iteration is the
  E-step plus four matrix-vector products (``G_t`` and the Gram matrix of
  each direction, read from device memory or L2) and the loop never leaves
  the kernel.

Working set and layout
----------------------
Per pair the Sinkhorn matrix is ``(n+1, m+1)`` (151 x 151 floats = 91 KB at
N = 150), its log-domain copy lives only during the first sweep, and the
uniform M-step streams ``G_t`` (154 x 150) and the two Gram matrices; the
exact systems (two 154 x 154) stay in XLA.  Matrices are held as
``tile x tile`` blocks (Triton needs power-of-two shapes; 32 x 32 pads 151 to
160, 12 % waste, where one 256 x 256 block would waste 65 %), unrolled in
Python over the block grid, so the compiler sees straight-line code on
register tensors and needs no barriers.  Point sets are passed transposed,
``(d, N)``, zero-padded to a multiple of the tile, with float masks.  All
arithmetic is float32 FMA and tree reductions on CUDA cores (no ``dot``, so
no TF32): the HIGHEST-precision equivalent.

Limits: ``n, m <= MAX_POINTS`` (256; the unrolled block code grows as
``(N / tile)^2``), ``d`` in {2, 3}, float32 only.  On a machine without a
GPU the kernels run in Pallas interpret mode (correct and slow: that is what
the tests use); the CPU path for real work stays
:func:`tpsn_jax.tps_rpm_bij`.  Gradients of the public functions flow
through the pure-JAX loop (``custom_vjp``: the backward pass differentiates
:func:`tpsn_jax._src.anneal.tps_rpm_core` at the same inputs).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from tpsn_jax._src import anneal, batch, tps
from tpsn_jax._src.linalg import loglinspace

try:  # the Triton dialect of Pallas (CompilerParams picks the Triton lowering on jax >= 0.10)
    from jax.experimental.pallas import triton as _pltriton
except ImportError:  # pragma: no cover - jax built without it
    _pltriton = None

MAX_POINTS = 256
_F32 = jnp.float32
_LOG_TINY = float(np.log(np.finfo(np.float32).tiny))
_EPS2 = float(np.finfo(np.float32).eps) ** 2


@dataclasses.dataclass(frozen=True)
class FusedConfig:
    """Static kernel options (hashable; a new value recompiles).

    Attributes:
      tile: side of the square blocks the matrices are split into (a power
        of two, >= 8).
      num_warps: warps per program instance (Triton).
      num_stages: software-pipelining depth (Triton).
      interpret: run the kernels in Pallas interpret mode; None chooses it
        on any backend but a GPU.
    """

    tile: int = 32
    num_warps: int = 4
    num_stages: int = 1
    interpret: Optional[bool] = None

    def __post_init__(self):
        if self.tile < 8 or self.tile & (self.tile - 1):
            raise ValueError(f"tile must be a power of two >= 8, got {self.tile}")
        if self.num_warps < 1 or self.num_warps & (self.num_warps - 1):
            raise ValueError(f"num_warps must be a power of two, got {self.num_warps}")


def _use_interpret(config: FusedConfig) -> bool:
    if config.interpret is not None:
        return bool(config.interpret)
    return jax.default_backend() not in ("gpu", "cuda", "rocm")


def _call(kernel, out_shape, config: FusedConfig, name: str):
    """``pl.pallas_call`` of a gridless per-pair kernel (``vmap`` adds the pair grid)."""
    kw = dict(out_shape=out_shape, interpret=_use_interpret(config), name=name)
    if _pltriton is not None and not kw["interpret"]:
        kw["compiler_params"] = _pltriton.CompilerParams(num_warps=config.num_warps,
                                                         num_stages=config.num_stages)
    return pl.pallas_call(kernel, **kw)


def _padded(count: int, tile: int) -> int:
    """Rows of a tile-padded axis holding ``count`` entries."""
    return tile * max(1, -(-count // tile))


def _pad_t(p_nd, rows: int):
    """``(n, d)`` -> ``(d, rows)``, zero-padded."""
    n = p_nd.shape[0]
    return jnp.pad(p_nd.astype(_F32).T, ((0, 0), (0, rows - n)))


def _pad_v(v_n, rows: int):
    return jnp.pad(v_n.astype(_F32), (0, rows - v_n.shape[0]))


def _pad_m(a_nm, rows: int, cols: int):
    return jnp.pad(a_nm.astype(_F32), ((0, rows - a_nm.shape[0]), (0, cols - a_nm.shape[1])))


# ---- code that runs inside the kernels: Python lists of blocks, unrolled -------------------

def _iota(tile: int, offset: int):
    return offset + jax.lax.broadcasted_iota(jnp.int32, (tile,), 0)


def _load_vectors(ref, rows: int, d: int, tile: int):
    """``[[ref[a, block r] for a in range(d)] for r in blocks]`` of a ``(d, rows)`` ref."""
    return [[ref[a, pl.ds(r * tile, tile)] for a in range(d)] for r in range(rows // tile)]


def _load_vector(ref, rows: int, tile: int):
    return [ref[pl.ds(r * tile, tile)] for r in range(rows // tile)]


def _safe_div(num, den, ok):
    ok = ok & (den > 0)
    return jnp.where(ok, num / jnp.where(ok, den, jnp.ones_like(den)), jnp.zeros_like(num))


def _rowsum(blocks):
    """``sum_c blocks[c].sum(axis=1)`` for one block row."""
    acc = jnp.sum(blocks[0], axis=1)
    for b in blocks[1:]:
        acc = acc + jnp.sum(b, axis=1)
    return acc


def _colsum(blocks):
    acc = jnp.sum(blocks[0], axis=0)
    for b in blocks[1:]:
        acc = acc + jnp.sum(b, axis=0)
    return acc


class _EStep(NamedTuple):
    k: list  # [r][c] exp-domain Sinkhorn blocks
    rho: list  # [r] row scalings
    gam: list  # [c] column scalings
    col_error: jax.Array


def _estep_blocks(xs, fxs, xms, ys, gys, yms, *, n, m, tile, temp, prior, frac, sinkhorn_iters):
    """Logits and outlier Sinkhorn of one pair on blocks (see the module docstring).

    ``xs[r][a]``: ``(tile,)`` coordinate ``a`` of source block ``r``; ``fxs``
    the same of ``f(x)``; ``xms[r]`` float masks; ``ys``/``gys``/``yms`` the
    target side.  ``n``, ``m`` (static) are the padded cloud lengths: the
    outlier row and column sit at indices ``n`` and ``m``.
    """
    n_rows, n_cols, d = len(xs), len(ys), len(xs[0])
    neg_inf = jnp.full((), -jnp.inf, _F32)
    nv = sum(jnp.sum(v) for v in xms)
    mv = sum(jnp.sum(v) for v in yms)
    rid = [_iota(tile, r * tile) for r in range(n_rows)]
    cid = [_iota(tile, c * tile) for c in range(n_cols)]
    row_in = [(rid[r] < n) & (xms[r] > 0) for r in range(n_rows)]
    row_out = [rid[r] == n for r in range(n_rows)]
    row_ok = [row_in[r] | row_out[r] for r in range(n_rows)]
    col_in = [(cid[c] < m) & (yms[c] > 0) for c in range(n_cols)]
    col_out = [cid[c] == m for c in range(n_cols)]
    col_ok = [col_in[c] | col_out[c] for c in range(n_cols)]
    denom = 2.0 * temp * (1.0 / nv + 1.0 / mv)
    log_prior = jnp.log(prior)
    log_corner = 0.5 * (jnp.log(nv * prior) + jnp.log(mv * prior))

    # log-domain matrix, blockwise
    logp = []
    for r in range(n_rows):
        ri, ro = row_in[r][:, None], row_out[r][:, None]
        line = []
        for c in range(n_cols):
            ci, co = col_in[c][None, :], col_out[c][None, :]
            fwd = (fxs[r][0][:, None] - ys[c][0][None, :]) ** 2
            inv = (xs[r][0][:, None] - gys[c][0][None, :]) ** 2
            for a in range(1, d):
                fwd = fwd + (fxs[r][a][:, None] - ys[c][a][None, :]) ** 2
                inv = inv + (xs[r][a][:, None] - gys[c][a][None, :]) ** 2
            logit = -(fwd / nv + inv / mv) / denom
            val = jnp.where(ri & ci, logit, neg_inf)
            val = jnp.where(ri & co, log_prior, val)
            val = jnp.where(ro & ci, log_prior, val)
            val = jnp.where(ro & co, log_corner, val)
            line.append(val)
        logp.append(line)

    # first column update from unit row scalings, in the log domain
    log_c = []
    for c in range(n_cols):
        cmax = jnp.max(logp[0][c], axis=0)
        for r in range(1, n_rows):
            cmax = jnp.maximum(cmax, jnp.max(logp[r][c], axis=0))
        cmax = jnp.where(col_ok[c], cmax, jnp.zeros_like(cmax))
        s = jnp.sum(jnp.exp(logp[0][c] - cmax[None, :]), axis=0)
        for r in range(1, n_rows):
            s = s + jnp.sum(jnp.exp(logp[r][c] - cmax[None, :]), axis=0)
        log_b = jnp.where(col_out[c], jnp.log(nv * frac), jnp.zeros_like(cmax))
        lse = cmax + jnp.log(jnp.where(col_ok[c], s, jnp.ones_like(s)))
        log_c.append(jnp.where(col_ok[c], log_b - lse, neg_inf))
    # rows scaled to unit maxima, then the exp domain (entries below `tiny` flushed)
    k = []
    for r in range(n_rows):
        q = [logp[r][c] + log_c[c][None, :] for c in range(n_cols)]
        u = jnp.max(q[0], axis=1)
        for c in range(1, n_cols):
            u = jnp.maximum(u, jnp.max(q[c], axis=1))
        u = jnp.where(row_ok[r], u, jnp.zeros_like(u))
        line = []
        for c in range(n_cols):
            shifted = q[c] - u[:, None]
            keep = shifted > _LOG_TINY
            line.append(jnp.where(keep, jnp.exp(jnp.where(keep, shifted, jnp.zeros_like(shifted))),
                                  jnp.zeros_like(shifted)))
        k.append(line)
    del logp

    ones_r = [jnp.ones((tile,), _F32)] * n_rows
    a_r = [jnp.where(row_in[r], ones_r[r], jnp.where(row_out[r], mv * frac, 0.0 * ones_r[r]))
           for r in range(n_rows)]
    b_c = [jnp.where(col_in[c], jnp.ones((tile,), _F32),
                     jnp.where(col_out[c], nv * frac, jnp.zeros((tile,), _F32)))
           for c in range(n_cols)]
    rho = [_safe_div(a_r[r], _rowsum(k[r]), row_ok[r]) for r in range(n_rows)]
    gam = [jnp.where(col_ok[c], jnp.ones((tile,), _F32), jnp.zeros((tile,), _F32))
           for c in range(n_cols)]

    def col_products(rho):
        return [_colsum([rho[r][:, None] * k[r][c] for r in range(n_rows)])
                for c in range(n_cols)]

    def sweep(_, carry):
        rho, _gam = carry
        kt_rho = col_products(rho)
        gam = [_safe_div(b_c[c], kt_rho[c], col_ok[c]) for c in range(n_cols)]
        rho = [_safe_div(a_r[r], _rowsum([k[r][c] * gam[c][None, :] for c in range(n_cols)]),
                         row_ok[r]) for r in range(n_rows)]
        return rho, gam

    if sinkhorn_iters > 1:
        rho, gam = jax.lax.fori_loop(0, sinkhorn_iters - 1, sweep, (rho, gam))
    kt_rho = col_products(rho)
    err = jnp.zeros((), _F32)
    for c in range(n_cols):
        dev = jnp.abs(gam[c] * kt_rho[c] - b_c[c])
        err = err + jnp.sum(jnp.where(col_ok[c], dev, jnp.zeros_like(dev)))
    return _EStep(k, rho, gam, err)


def _targets_blocks(es: _EStep, xs, fxs, xms, ys, gys, yms, *, n, m, tile, uniform):
    """Virtual targets and weights of both directions from the balanced blocks.

    Returns ``(targ_f, wt_f, targ_g, wt_g)``: ``targ_f[r][a]`` / ``wt_f[r]``
    on the source blocks, ``targ_g[c][a]`` / ``wt_g[c]`` on the target ones.
    """
    k, rho, gam = es.k, es.rho, es.gam
    n_rows, n_cols, d = len(xs), len(ys), len(xs[0])
    rid = [_iota(tile, r * tile) for r in range(n_rows)]
    cid = [_iota(tile, c * tile) for c in range(n_cols)]
    gam_in = [jnp.where(cid[c] < m, gam[c], jnp.zeros_like(gam[c])) for c in range(n_cols)]
    rho_in = [jnp.where(rid[r] < n, rho[r], jnp.zeros_like(rho[r])) for r in range(n_rows)]
    nv = jnp.maximum(sum(jnp.sum(v) for v in xms), 1.0)
    mv = jnp.maximum(sum(jnp.sum(v) for v in yms), 1.0)

    # forward: row sums of the inlier block and its products with y
    mass_f, ysum_f = [], []
    for r in range(n_rows):
        kg = [k[r][c] * gam_in[c][None, :] for c in range(n_cols)]
        mass_f.append(rho[r] * _rowsum(kg))
        ysum_f.append([rho[r] * _rowsum([kg[c] * ys[c][a][None, :] for c in range(n_cols)])
                       for a in range(d)])
    # backward: column sums and products with x
    mass_g, xsum_g = [], []
    for c in range(n_cols):
        rk = [rho_in[r][:, None] * k[r][c] for r in range(n_rows)]
        mass_g.append(gam[c] * _colsum(rk))
        xsum_g.append([gam[c] * _colsum([rk[r] * xs[r][a][:, None] for r in range(n_rows)])
                       for a in range(d)])

    def finish(mass, psum, cur, masks, ids, count, valid):
        ins = [(ids[i] < count) & (masks[i] > 0) for i in range(len(mass))]
        if uniform:
            targ = [[jnp.where(ins[i], psum[i][a] + (1.0 - mass[i]) * cur[i][a],
                               jnp.zeros_like(mass[i])) for a in range(d)]
                    for i in range(len(mass))]
            wt = [jnp.where(ins[i], jnp.ones_like(mass[i]), jnp.zeros_like(mass[i])) / valid
                  for i in range(len(mass))]
            return targ, wt
        pos = [mass[i] > 0 for i in range(len(mass))]
        targ = [[_safe_div(psum[i][a], mass[i], pos[i]) for a in range(d)]
                for i in range(len(mass))]
        wt = [jnp.where(ins[i], mass[i], jnp.zeros_like(mass[i])) / valid
              for i in range(len(mass))]
        top = jnp.max(wt[0])
        for w in wt[1:]:
            top = jnp.maximum(top, jnp.max(w))
        wt = [jnp.where(w > _EPS2 * top, w, jnp.zeros_like(w)) for w in wt]
        return targ, wt

    targ_f, wt_f = finish(mass_f, ysum_f, fxs, xms, rid, n, nv)
    targ_g, wt_g = finish(mass_g, xsum_g, gys, yms, cid, m, mv)
    return targ_f, wt_f, targ_g, wt_g


def _store_vectors(ref, vecs, tile):
    for r, per_axis in enumerate(vecs):
        for a, v in enumerate(per_axis):
            ref[a, pl.ds(r * tile, tile)] = v


def _store_vector(ref, vec, tile):
    for r, v in enumerate(vec):
        ref[pl.ds(r * tile, tile)] = v


def _store_corr(ref, es: _EStep, n, m, tile):
    n_rows, n_cols = len(es.rho), len(es.gam)
    for r in range(n_rows):
        ri = (_iota(tile, r * tile) < n)[:, None]
        for c in range(n_cols):
            ci = (_iota(tile, c * tile) < m)[None, :]
            full = es.rho[r][:, None] * es.k[r][c] * es.gam[c][None, :]
            ref[pl.ds(r * tile, tile), pl.ds(c * tile, tile)] = jnp.where(
                ri & ci, full, jnp.zeros_like(full))


def _pack(values, shape):
    """A small ``shape`` block with ``values[(i, j)]`` scalars at their positions (0 elsewhere)."""
    if len(shape) == 1:
        idx = jax.lax.broadcasted_iota(jnp.int32, shape, 0)
        out = jnp.zeros(shape, _F32)
        for (i,), v in values.items():
            out = jnp.where(idx == i, v, out)
        return out
    ii = jax.lax.broadcasted_iota(jnp.int32, shape, 0)
    jj = jax.lax.broadcasted_iota(jnp.int32, shape, 1)
    out = jnp.zeros(shape, _F32)
    for (i, j), v in values.items():
        out = jnp.where((ii == i) & (jj == j), v, out)
    return out


# ---- the E-step kernel (both M-step variants; the exact M-step solves in XLA) --------------

def _estep_kernel(*, n, m, d, tile, rows, cols, sinkhorn_iters, uniform, with_corr):
    def kernel(x_ref, y_ref, fx_ref, gy_ref, xm_ref, ym_ref, s_ref, *outs):
        tf_ref, wf_ref, tg_ref, wg_ref, err_ref = outs[:5]
        xs = _load_vectors(x_ref, rows, d, tile)
        ys = _load_vectors(y_ref, cols, d, tile)
        fxs = _load_vectors(fx_ref, rows, d, tile)
        gys = _load_vectors(gy_ref, cols, d, tile)
        xms = _load_vector(xm_ref, rows, tile)
        yms = _load_vector(ym_ref, cols, tile)
        es = _estep_blocks(xs, fxs, xms, ys, gys, yms, n=n, m=m, tile=tile, temp=s_ref[0],
                           prior=s_ref[1], frac=s_ref[2], sinkhorn_iters=sinkhorn_iters)
        targ_f, wt_f, targ_g, wt_g = _targets_blocks(es, xs, fxs, xms, ys, gys, yms, n=n, m=m,
                                                     tile=tile, uniform=uniform)
        _store_vectors(tf_ref, targ_f, tile)
        _store_vector(wf_ref, wt_f, tile)
        _store_vectors(tg_ref, targ_g, tile)
        _store_vector(wg_ref, wt_g, tile)
        err_ref[...] = _pack({(0,): es.col_error}, (8,))
        if with_corr:
            _store_corr(outs[5], es, n, m, tile)
    return kernel


def _check_sizes(n, m, d):
    if n > MAX_POINTS or m > MAX_POINTS:
        raise ValueError(f"the fused kernels take clouds of at most {MAX_POINTS} points, got "
                         f"n = {n}, m = {m} (use tpsn_jax.tps_rpm_bij)")
    if d not in (2, 3):
        raise ValueError(f"the fused kernels need d in (2, 3), got {d}")


def estep_fused(x_nd, y_md, fx_nd, gy_md, x_mask_n, y_mask_m, temp, outlier_prior,
                outlier_frac, *, sinkhorn_iters: int, uniform_weights: bool = False,
                with_corr: bool = False, config: FusedConfig = FusedConfig()):
    """One fused E-step of bidirectional TPS-RPM for one pair (``vmap`` batches pairs).

    Args:
      x_nd, y_md: ``(n, d)`` source and ``(m, d)`` target clouds (length units, e.g. m).
      fx_nd, gy_md: the current warps' values ``f(x)`` and ``g(y)``.
      x_mask_n, y_mask_m: bool masks (False on padding).
      temp: temperature (squared length units).
      outlier_prior, outlier_frac: as in :func:`tpsn_jax.tps_rpm_bij`.
      sinkhorn_iters: Sinkhorn sweeps (static).
      uniform_weights: targets of :func:`tpsn_jax._src.anneal.uniform_targets`
        instead of :func:`~tpsn_jax._src.anneal.forward_targets` (static).
      with_corr: also return the ``(n, m)`` correspondence (static).
      config: :class:`FusedConfig`.

    Returns:
      ``(targ_nd, wt_n, targ_md, wt_m, col_error, corr_nm or None)``, as the
      pure-JAX E-step and targets of :func:`tpsn_jax._src.anneal.tps_rpm_core`.
    """
    n, d = x_nd.shape
    m = y_md.shape[0]
    _check_sizes(n, m, d)
    t = config.tile
    rows, cols = _padded(n + 1, t), _padded(m + 1, t)
    kernel = _estep_kernel(n=n, m=m, d=d, tile=t, rows=rows, cols=cols,
                           sinkhorn_iters=sinkhorn_iters, uniform=uniform_weights,
                           with_corr=with_corr)
    f32 = functools.partial(jax.ShapeDtypeStruct, dtype=_F32)
    out_shape = [f32((d, rows)), f32((rows,)), f32((d, cols)), f32((cols,)), f32((8,))]
    if with_corr:
        out_shape.append(f32((rows, cols)))
    scal = jnp.stack([jnp.asarray(temp, _F32), jnp.asarray(outlier_prior, _F32),
                      jnp.asarray(outlier_frac, _F32)] + [jnp.zeros((), _F32)] * 5)
    outs = _call(kernel, tuple(out_shape), config, "tps_rpm_bij_estep")(
        _pad_t(x_nd, rows), _pad_t(y_md, cols), _pad_t(fx_nd, rows), _pad_t(gy_md, cols),
        _pad_v(x_mask_n, rows), _pad_v(y_mask_m, cols), scal)
    dt = x_nd.dtype
    targ_nd = outs[0][:, :n].T.astype(dt)
    targ_md = outs[2][:, :m].T.astype(dt)
    corr = outs[5][:n, :m].astype(dt) if with_corr else None
    return (targ_nd, outs[1][:n].astype(dt), targ_md, outs[3][:m].astype(dt),
            outs[4][0].astype(dt), corr)


# ---- the whole uniform-weight anneal in one kernel -----------------------------------------

def _fit_projection(g_ref, h_ref, k_ref, t, targ, wt, xs, xms, *, n, d, tile, rows, sys_rows,
                    centre, scale, rot, bend):
    """Uniform-weight refit on blocks: ``sol = G_t targ + h_t``, unscaled, values and terms."""
    n_rows = rows // tile
    n_sol = sys_rows // tile
    sol = []
    for q in range(n_sol):
        blocks = [g_ref[t, pl.ds(q * tile, tile), pl.ds(c * tile, tile)] for c in range(n_rows)]
        sol.append([_rowsum([blocks[c] * targ[c][a][None, :] for c in range(n_rows)])
                    + h_ref[t, a, pl.ds(q * tile, tile)] for a in range(d)])
    sid = [_iota(tile, q * tile) for q in range(n_sol)]
    w = [[jnp.where(sid[r] < n, sol[r][a], jnp.zeros_like(sol[r][a])) for a in range(d)]
         for r in range(n_rows)]
    aff_s = [[sum(jnp.sum(jnp.where(sid[q] == n + e, sol[q][a], jnp.zeros_like(sol[q][a])))
                  for q in range(n_sol)) for a in range(d)] for e in range(d + 1)]
    lin = [[aff_s[1 + b][g] / scale[b] for g in range(d)] for b in range(d)]
    trans = [aff_s[0][g] - sum((centre[b] / scale[b]) * aff_s[1 + b][g] for b in range(d))
             for g in range(d)]
    kw, vals = [], []
    data = jnp.zeros((), _F32)
    bend_sum = jnp.zeros((), _F32)
    for r in range(n_rows):
        blocks = [k_ref[pl.ds(r * tile, tile), pl.ds(c * tile, tile)] for c in range(n_rows)]
        kw_r = [_rowsum([blocks[c] * w[c][g][None, :] for c in range(n_rows)]) for g in range(d)]
        on = xms[r] > 0
        vals_r = []
        for g in range(d):
            aff_part = trans[g] + sum(xs[r][b] * lin[b][g] for b in range(d))
            v = kw_r[g] + jnp.where(on, aff_part, jnp.zeros_like(aff_part))
            res = v - targ[r][g]
            data = data + jnp.sum(wt[r] * res * res)
            bend_sum = bend_sum + jnp.sum(w[r][g] * kw_r[g])
            vals_r.append(v)
        vals.append(vals_r)
    rot_term = sum(rot[b] * sum((lin[b][g] - (1.0 if b == g else 0.0)) ** 2 for g in range(d))
                   for b in range(d))
    return w, lin, trans, vals, (data, bend * bend_sum, rot_term)


def _anneal_kernel(*, n, m, d, tile, rows, cols, sys_f, sys_g, n_iter, em_iter, sinkhorn_iters):
    total = n_iter * em_iter

    def kernel(x_ref, y_ref, xm_ref, ym_ref, fx0_ref, gy0_ref, kx_ref, ky_ref, gf_ref, hf_ref,
               gg_ref, hg_ref, sched_ref, p_ref,
               wf_ref, af_ref, wg_ref, ag_ref, corr_ref, cost_ref, trace_ref):
        xs = _load_vectors(x_ref, rows, d, tile)
        ys = _load_vectors(y_ref, cols, d, tile)
        xms = _load_vector(xm_ref, rows, tile)
        yms = _load_vector(ym_ref, cols, tile)
        prior, frac = p_ref[0], p_ref[1]
        rot = [p_ref[2 + b] for b in range(d)]
        cen_f = [p_ref[5 + b] for b in range(d)]
        scl_f = [p_ref[8 + b] for b in range(d)]
        cen_g = [p_ref[11 + b] for b in range(d)]
        scl_g = [p_ref[14 + b] for b in range(d)]

        def step(s, carry):
            fxs, gys = carry
            t = s if em_iter == 1 else jax.lax.div(s, jnp.int32(em_iter))
            temp, bend = sched_ref[0, t], sched_ref[1, t]
            es = _estep_blocks(xs, fxs, xms, ys, gys, yms, n=n, m=m, tile=tile, temp=temp,
                               prior=prior, frac=frac, sinkhorn_iters=sinkhorn_iters)
            targ_f, wt_f, targ_g, wt_g = _targets_blocks(es, xs, fxs, xms, ys, gys, yms, n=n,
                                                         m=m, tile=tile, uniform=True)
            w_f, lin_f, tr_f, vals_f, cost_f = _fit_projection(
                gf_ref, hf_ref, kx_ref, t, targ_f, wt_f, xs, xms, n=n, d=d, tile=tile, rows=rows,
                sys_rows=sys_f, centre=cen_f, scale=scl_f, rot=rot, bend=bend)
            w_g, lin_g, tr_g, vals_g, cost_g = _fit_projection(
                gg_ref, hg_ref, ky_ref, t, targ_g, wt_g, ys, yms, n=m, d=d, tile=tile, rows=cols,
                sys_rows=sys_g, centre=cen_g, scale=scl_g, rot=rot, bend=bend)
            costs = cost_f + cost_g

            def store_trace():
                vals = {(i,): costs[i] for i in range(6)}
                vals[(6,)] = es.col_error
                trace_ref[t, :] = _pack(vals, (8,))

            if em_iter == 1:
                store_trace()
            else:
                pl.when(jax.lax.rem(s, jnp.int32(em_iter)) == em_iter - 1)(store_trace)

            @pl.when(s == total - 1)
            def _():
                _store_corr(corr_ref, es, n, m, tile)
                _store_vectors(wf_ref, w_f, tile)
                _store_vectors(wg_ref, w_g, tile)
                for ref, lin, tr in ((af_ref, lin_f, tr_f), (ag_ref, lin_g, tr_g)):
                    vals = {(0, g): tr[g] for g in range(d)}
                    vals.update({(1 + b, g): lin[b][g] for b in range(d) for g in range(d)})
                    ref[...] = _pack(vals, (4, 4))
                cost_ref[...] = _pack({(i,): costs[i] for i in range(6)}, (8,))

            return vals_f, vals_g

        fx0 = _load_vectors(fx0_ref, rows, d, tile)
        gy0 = _load_vectors(gy0_ref, cols, d, tile)
        jax.lax.fori_loop(0, total, step, (fx0, gy0))
    return kernel


def _proj_blocks(proj, rows: int, sys_rows: int):
    """``(g_tNn, h_tNd)`` -> ``G`` ``(t, sys_rows, rows)`` and ``h`` ``(t, d, sys_rows)``, padded."""
    g_tNn, h_tNd = proj
    t, big_n, n = g_tNn.shape
    g = jnp.pad(g_tNn.astype(_F32), ((0, 0), (0, sys_rows - big_n), (0, rows - n)))
    h = jnp.pad(jnp.swapaxes(h_tNd.astype(_F32), 1, 2), ((0, 0), (0, 0), (0, sys_rows - big_n)))
    return g, h


def anneal_uniform_fused(x_nd, y_md, x_mask_n, y_mask_m, params: anneal.RPMParams, sys_f, sys_g,
                         proj_f, proj_g, fx0_nd, gy0_md, *, n_iter: int, em_iter: int,
                         sinkhorn_iters: int, config: FusedConfig = FusedConfig()):
    """The whole uniform-weight bidirectional anneal of one pair in one kernel.

    Args:
      x_nd, y_md, x_mask_n, y_mask_m: the pair (see :func:`estep_fused`).
      params: :class:`tpsn_jax._src.anneal.RPMParams` (``rot_d`` the systems').
      sys_f, sys_g: :class:`tpsn_jax._src.tps.TPSSystem` of ``x`` and ``y``.
      proj_f, proj_g: per-iteration fit maps ``(g_tNn, h_tNd)``
        (:func:`tpsn_jax._src.batch.projections` of the bend schedule).
      fx0_nd, gy0_md: the initial warps' values.
      n_iter, em_iter, sinkhorn_iters: static counts.

    Returns:
      ``(w_nd, aff_Dd, w_md, aff_g_Dd, corr_nm, cost_6, trace_cost_t6, trace_err_t)``.
    """
    n, d = x_nd.shape
    m = y_md.shape[0]
    _check_sizes(n, m, d)
    tile = config.tile
    rows, cols = _padded(n + 1, tile), _padded(m + 1, tile)
    sys_rf, sys_rg = _padded(n + d + 1, tile), _padded(m + d + 1, tile)
    t_rows = max(8, 1 << (n_iter - 1).bit_length())
    gf, hf = _proj_blocks(proj_f, rows, sys_rf)
    gg, hg = _proj_blocks(proj_g, cols, sys_rg)
    temps_t = loglinspace(params.temp_init, params.temp_final, n_iter)
    bends_t = loglinspace(params.bend_init, params.bend_final, n_iter)
    sched = jnp.pad(jnp.stack([temps_t, bends_t]).astype(_F32), ((0, 0), (0, t_rows - n_iter)))
    pvec = jnp.zeros((32,), _F32)
    pvec = pvec.at[0].set(params.outlier_prior).at[1].set(params.outlier_frac)
    pvec = pvec.at[2:2 + d].set(params.rot_d).at[5:5 + d].set(sys_f.centre_d)
    pvec = pvec.at[8:8 + d].set(sys_f.scale_d).at[11:11 + d].set(sys_g.centre_d)
    pvec = pvec.at[14:14 + d].set(sys_g.scale_d)
    kernel = _anneal_kernel(n=n, m=m, d=d, tile=tile, rows=rows, cols=cols, sys_f=sys_rf,
                            sys_g=sys_rg, n_iter=n_iter, em_iter=em_iter,
                            sinkhorn_iters=sinkhorn_iters)
    f32 = functools.partial(jax.ShapeDtypeStruct, dtype=_F32)
    out_shape = (f32((d, rows)), f32((4, 4)), f32((d, cols)), f32((4, 4)), f32((rows, cols)),
                 f32((8,)), f32((t_rows, 8)))
    outs = _call(kernel, out_shape, config, "tps_rpm_bij_uniform_anneal")(
        _pad_t(x_nd, rows), _pad_t(y_md, cols), _pad_v(x_mask_n, rows), _pad_v(y_mask_m, cols),
        _pad_t(fx0_nd, rows), _pad_t(gy0_md, cols), _pad_m(sys_f.k_NN, rows, rows),
        _pad_m(sys_g.k_NN, cols, cols), gf, hf, gg, hg, sched, pvec)
    wf, af, wg, ag, corr, cost, trace = outs
    dt = x_nd.dtype
    return (wf[:, :n].T.astype(dt), af[:d + 1, :d].astype(dt), wg[:, :m].T.astype(dt),
            ag[:d + 1, :d].astype(dt), corr[:n, :m].astype(dt), cost[:6].astype(dt),
            trace[:n_iter, :6].astype(dt), trace[:n_iter, 6].astype(dt))


# ---- the registration loops on the kernels --------------------------------------------------

def _initial(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats, y_stats):
    scale_d, trans_d = anneal.median_scale_init(x_nd, y_md, x_mask_n, y_mask_m, x_stats, y_stats)
    f0 = tps.affine_spline(x_nd, jnp.diag(scale_d), trans_d)
    g0 = tps.affine_spline(y_md, jnp.diag(1.0 / scale_d), -trans_d / scale_d)
    return f0, g0, tps.apply_functionals(sys_f, f0.w_nd, f0.aff_Dd), tps.apply_functionals(
        sys_g, g0.w_nd, g0.aff_Dd)


def _exact_forward(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats, y_stats, *,
                   n_iter, em_iter, sinkhorn_iters, config):
    """Fused E-step kernel + the library's LU solve, iteration by iteration."""
    dt = x_nd.dtype
    bends_t = loglinspace(params.bend_init, params.bend_final, n_iter)
    temps_t = loglinspace(params.temp_init, params.temp_final, n_iter)
    f0, g0, fx0, gy0 = _initial(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats,
                                y_stats)

    def em_step(fx_nd, gy_md, bend, temp, with_corr):
        targ_f, wt_f, targ_g, wt_g, err, corr = estep_fused(
            x_nd, y_md, fx_nd, gy_md, x_mask_n, y_mask_m, temp, params.outlier_prior,
            params.outlier_frac, sinkhorn_iters=sinkhorn_iters, with_corr=with_corr,
            config=config)
        w_f, aff_f = tps.solve_tps_system(sys_f, targ_f, wt_f, bend)
        fx_nd, cost_f = tps.fit_values_and_terms(sys_f, w_f, aff_f, targ_f, wt_f, bend,
                                                 params.rot_d)
        w_g, aff_g = tps.solve_tps_system(sys_g, targ_g, wt_g, bend)
        gy_md, cost_g = tps.fit_values_and_terms(sys_g, w_g, aff_g, targ_g, wt_g, bend,
                                                 params.rot_d)
        return (w_f, aff_f, w_g, aff_g, jnp.concatenate([cost_f, cost_g]), err, fx_nd,
                gy_md), corr

    def outer(carry, sched):
        bend, temp = sched
        carry = jax.lax.fori_loop(0, em_iter, lambda _, c: em_step(c[6], c[7], bend, temp,
                                                                    False)[0], carry)
        return carry, anneal.RPMTrace(temp, bend, carry[4], carry[5])

    init = (f0.w_nd, f0.aff_Dd, g0.w_nd, g0.aff_Dd, jnp.zeros((6,), dt), jnp.zeros((), dt),
            fx0, gy0)
    carry, trace = jax.lax.scan(outer, init, (bends_t[:-1], temps_t[:-1]))
    bend, temp = bends_t[-1], temps_t[-1]
    if em_iter > 1:
        carry = jax.lax.fori_loop(0, em_iter - 1, lambda _, c: em_step(c[6], c[7], bend, temp,
                                                                        False)[0], carry)
    carry, corr = em_step(carry[6], carry[7], bend, temp, True)
    last = anneal.RPMTrace(temp[None], bend[None], carry[4][None], carry[5][None])
    trace = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), trace, last)
    f = tps.ThinPlateSpline(x_nd, carry[0], carry[1])
    g = tps.ThinPlateSpline(y_md, carry[2], carry[3])
    return anneal.CoreResult(f, g, corr, carry[4], trace)


def _uniform_forward(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats, y_stats,
                     proj_f, proj_g, *, n_iter, em_iter, sinkhorn_iters, config):
    _, _, fx0, gy0 = _initial(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats,
                              y_stats)
    w_f, aff_f, w_g, aff_g, corr, cost, t_cost, t_err = anneal_uniform_fused(
        x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, proj_f, proj_g, fx0, gy0,
        n_iter=n_iter, em_iter=em_iter, sinkhorn_iters=sinkhorn_iters, config=config)
    trace = anneal.RPMTrace(loglinspace(params.temp_init, params.temp_final, n_iter),
                            loglinspace(params.bend_init, params.bend_final, n_iter), t_cost, t_err)
    return anneal.CoreResult(tps.ThinPlateSpline(x_nd, w_f, aff_f),
                                     tps.ThinPlateSpline(y_md, w_g, aff_g), corr, cost, trace)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _fused_pair(static, x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats, y_stats,
                proj_f, proj_g):
    counts, uniform, config = static
    if uniform:
        return _uniform_forward(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats,
                                y_stats, proj_f, proj_g, config=config, **dict(counts))
    return _exact_forward(x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats,
                          y_stats, config=config, **dict(counts))


def _reference_pair(static, *args):
    counts, uniform, _ = static
    x_nd, y_md, x_mask_n, y_mask_m, params, sys_f, sys_g, x_stats, y_stats, proj_f, proj_g = args
    return anneal.tps_rpm_core(x_nd, y_md, x_mask_n, y_mask_m, params, None, bidirectional=True,
                               sys_f=sys_f, sys_g=sys_g, x_stats=x_stats, y_stats=y_stats,
                               uniform_weights=uniform, proj_f=proj_f, proj_g=proj_g,
                               **dict(counts))


def _fused_pair_fwd(static, *args):
    return _fused_pair(static, *args), args


def _fused_pair_bwd(static, args, ct):
    _, vjp = jax.vjp(functools.partial(_reference_pair, static), *args)
    return vjp(ct)


_fused_pair.defvjp(_fused_pair_fwd, _fused_pair_bwd)


def tps_rpm_bij_fused_core(x_nd, y_md, x_mask_n, y_mask_m, params: anneal.RPMParams, *,
                           n_iter: int, em_iter: int, sinkhorn_iters: int, sys_f=None,
                           sys_g=None, x_stats=None, y_stats=None, uniform_weights: bool = False,
                           proj_f=None, proj_g=None,
                           config: FusedConfig = FusedConfig()) -> anneal.CoreResult:
    """Traceable fused bidirectional TPS-RPM; the arguments of :func:`tpsn_jax._src.anneal.tps_rpm_core`.

    Exact weights: the fused E-step kernel and the LU solve per iteration;
    ``uniform_weights``: the one-kernel anneal (``proj_f``/``proj_g``
    computed here when not given).  Float32 only; the same result as
    ``tps_rpm_core(..., bidirectional=True)`` up to float rounding, and its
    gradients (``custom_vjp`` through that loop).
    """
    if x_nd.dtype != jnp.float32 or y_md.dtype != jnp.float32:
        raise TypeError(f"the fused kernels compute in float32, got {x_nd.dtype} / {y_md.dtype}")
    if (proj_f is not None or proj_g is not None) and not uniform_weights:
        raise ValueError("proj_f / proj_g need uniform_weights=True")
    _check_sizes(x_nd.shape[0], y_md.shape[0], x_nd.shape[1])
    if sys_f is None:
        sys_f = tps.prepare_tps_system(x_nd, x_mask_n, params.rot_d)
    if sys_g is None:
        sys_g = tps.prepare_tps_system(y_md, y_mask_m, params.rot_d)
    if x_stats is None:
        x_stats = anneal.cloud_stats(x_nd, x_mask_n)
    if y_stats is None:
        y_stats = anneal.cloud_stats(y_md, y_mask_m)
    if uniform_weights:
        bends_t = loglinspace(params.bend_init, params.bend_final, n_iter)
        if proj_f is None:
            proj_f = batch.projections(sys_f, x_mask_n, bends_t)
        if proj_g is None:
            proj_g = batch.projections(sys_g, y_mask_m, bends_t)
    counts = (("em_iter", em_iter), ("n_iter", n_iter), ("sinkhorn_iters", sinkhorn_iters))
    return _fused_pair((counts, bool(uniform_weights), config), x_nd, y_md, x_mask_n, y_mask_m,
                       params, sys_f, sys_g, x_stats, y_stats, proj_f, proj_g)


# ---- the demonstration bank -----------------------------------------------------------------

def register_to_demos_fused_core(bank: batch.DemoBank, y_md, y_mask_m, params: anneal.RPMParams,
                                 *, n_iter: int, em_iter: int, sinkhorn_iters: int,
                                 config: FusedConfig = FusedConfig()
                                 ) -> anneal.CoreResult:
    """Traceable fused :func:`tpsn_jax._src.batch.register_to_demos_core` (leading ``k`` axis).

    A uniform-weight bank (``bank.proj_k`` set) runs the one-kernel anneal,
    an exact bank the fused E-step plus the batched LU solve.
    """
    sys_g = tps.prepare_tps_system(y_md, y_mask_m, params.rot_d)
    y_stats = anneal.cloud_stats(y_md, y_mask_m)
    uniform = bank.proj_k is not None
    proj_g = batch.projections(sys_g, y_mask_m, bank.bends_t) if uniform else None

    def one(x_nd, x_mask_n, sys_f, ext_d, med_d, proj_f):
        return tps_rpm_bij_fused_core(x_nd, y_md, x_mask_n, y_mask_m, params, n_iter=n_iter,
                                      em_iter=em_iter, sinkhorn_iters=sinkhorn_iters,
                                      sys_f=sys_f, sys_g=sys_g, x_stats=(ext_d, med_d),
                                      y_stats=y_stats, uniform_weights=uniform, proj_f=proj_f,
                                      proj_g=proj_g, config=config)

    return jax.vmap(one)(bank.x_knd, bank.mask_kn, bank.sys_k, bank.ext_kd, bank.med_kd,
                         bank.proj_k)


def register_many_fused_core(bank: batch.DemoBank, y_bmd, y_mask_bm, params: anneal.RPMParams,
                             *, n_iter: int, em_iter: int, sinkhorn_iters: int,
                             config: FusedConfig = FusedConfig()) -> anneal.CoreResult:
    """Traceable fused :func:`tpsn_jax._src.batch.register_many_core` (leading ``(b, k)`` axes)."""
    def one_test(y_md, y_mask_m):
        return register_to_demos_fused_core(bank, y_md, y_mask_m, params, n_iter=n_iter,
                                            em_iter=em_iter, sinkhorn_iters=sinkhorn_iters,
                                            config=config)

    return jax.vmap(one_test)(y_bmd, y_mask_bm)
