r"""Fused GPU kernels (Pallas, Triton lowering) for bidirectional TPS-RPM.

The pure-JAX loop of :mod:`tpsn_jax._src.anneal` launches about a hundred small
kernels per annealing iteration on a GPU and re-reads every ``(n+1, m+1)``
matrix from device memory at each Sinkhorn sweep.  Here one Pallas program
instance handles one registration pair and keeps the pair's matrices in its
own registers and in small per-pair scratch buffers, meant to be served by
the SM's L1 and the L2 cache rather than device memory (measured in
``benchmarks/RESULTS.md``).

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
N = 150) and the uniform M-step streams ``G_t`` (154 x 150) and the two Gram
matrices; the exact systems (two 154 x 154) stay in XLA.  Matrices are
handled as ``tile x tile`` blocks (Triton needs power-of-two shapes; 32 x 32
pads 151 to 160, 12 % waste, where one 256 x 256 block would waste 65 %) in
``fori_loop`` s over the block grid, so the program's size does not depend on
the number of blocks.  Blocks and the row / column scalings pass between the
phases of an E-step (column log-sum-exp, row initialisation, each half sweep,
targets) through per-pair scratch in device memory (extra outputs of the
kernel, small enough for L1/L2 at these sizes), with a barrier of the program's
threads between phases; when the matrix is a single block it stays in
registers.  Point sets are passed transposed, ``(d, N)``, zero-padded to a
multiple of the tile, with float masks.  All arithmetic is float32 FMA and
tree reductions on CUDA cores (no ``dot``, so no TF32): the
HIGHEST-precision equivalent.

Limits: ``n, m <= MAX_POINTS`` (256), ``d`` in {2, 3}, float32 only.  On a machine without a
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
      recompute: rebuild each block of the Sinkhorn matrix from the points at
        every read (one ``exp`` per entry and sweep) instead of storing the
        matrix in per-pair scratch and reading it back: arithmetic in place
        of memory traffic.  The values are the same.
      interpret: run the kernels in Pallas interpret mode; None chooses it
        on any backend but a GPU.
    """

    tile: int = 32
    num_warps: int = 4
    num_stages: int = 1
    recompute: bool = False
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


# ---- code that runs inside the kernels: loops over tiles -----------------------------------

class _Layout(NamedTuple):
    """Static shapes of one pair inside a kernel.

    ``n``, ``m``: cloud lengths (the outlier row and column sit at indices
    ``n`` and ``m``); ``rows``, ``cols``: their tile-padded lengths (``n + 1``,
    ``m + 1`` rounded up); ``barrier``: synchronise the program's threads
    between phases that pass data through device memory (off in interpret
    mode, where the program runs sequentially); ``recompute``: see
    :class:`FusedConfig`.
    """

    n: int
    m: int
    d: int
    tile: int
    rows: int
    cols: int
    barrier: bool
    recompute: bool = False

    @property
    def n_rows(self):
        return self.rows // self.tile

    @property
    def n_cols(self):
        return self.cols // self.tile

    @property
    def single_block(self):
        """The whole matrix is one block (held in registers, no ``K`` scratch)."""
        return self.n_rows == 1 and self.n_cols == 1

    @property
    def stores_k(self):
        """The matrix's blocks live in the ``K`` scratch (neither held nor recomputed)."""
        return not (self.single_block or self.recompute)


def _blk(i, tile):
    """The ``i``-th ``tile``-long slice (``i`` a Python or traced int)."""
    if isinstance(i, int):
        return pl.ds(i * tile, tile)
    return pl.ds(pl.multiple_of(i * tile, tile), tile)


def _loop(count, body, init):
    """``fori_loop(0, count, body, init)``; a single iteration runs inline (static index 0)."""
    if count == 1:
        return body(0, init)
    return jax.lax.fori_loop(0, count, body, init)


def _each(count, body):
    """``body(i)`` for ``i < count``, for its side effects on refs."""
    def step(i, carry):
        body(i)
        return carry
    _loop(count, step, 0)


def _sync(lay: _Layout):
    if lay.barrier:
        _pltriton.debug_barrier()


def _iota(tile: int, offset):
    return offset + jax.lax.broadcasted_iota(jnp.int32, (tile,), 0)


def _safe_div(num, den, ok):
    ok = ok & (den > 0)
    return jnp.where(ok, num / jnp.where(ok, den, jnp.ones_like(den)), jnp.zeros_like(num))


def _zeros(tile):
    return jnp.zeros((tile,), _F32)


def _vsum(ref, count, tile):
    """Sum of a tile-padded vector ref."""
    return _loop(count, lambda i, acc: acc + jnp.sum(ref[_blk(i, tile)]),
                 jnp.zeros((), _F32))


class _Pair(NamedTuple):
    """Refs of one pair (transposed ``(d, rows)`` points, float masks) and the counts of
    valid points ``nv``, ``mv`` (see :func:`_make_pair`)."""

    lay: _Layout
    x: object
    fx: object
    xm: object
    y: object
    gy: object
    ym: object
    nv: jax.Array
    mv: jax.Array

    def pts(self, ref, i):
        return [ref[a, _blk(i, self.lay.tile)] for a in range(self.lay.d)]

    def rows(self, r):
        """(inlier, outlier, valid) flags of source block ``r``."""
        rid = _iota(self.lay.tile, r * self.lay.tile)
        inl = (rid < self.lay.n) & (self.xm[_blk(r, self.lay.tile)] > 0)
        out = rid == self.lay.n
        return inl, out, inl | out

    def cols(self, c):
        cid = _iota(self.lay.tile, c * self.lay.tile)
        inl = (cid < self.lay.m) & (self.ym[_blk(c, self.lay.tile)] > 0)
        out = cid == self.lay.m
        return inl, out, inl | out


def _make_pair(lay, x, fx, xm, y, gy, ym) -> _Pair:
    """A :class:`_Pair`, its mask counts summed once."""
    return _Pair(lay, x, fx, xm, y, gy, ym, _vsum(xm, lay.n_rows, lay.tile),
                 _vsum(ym, lay.n_cols, lay.tile))


class _Sinkhorn(NamedTuple):
    """Scratch refs of the balanced matrix: ``K`` blocks, row/column scalings, column logs,
    row shifts."""

    k: object
    rho: object
    gam: object
    log_c: object
    top: object


def _estep(p: _Pair, s: _Sinkhorn, *, temp, prior, frac, sinkhorn_iters):
    """Logits and outlier Sinkhorn of one pair (see the module docstring).

    Writes the exp-domain matrix to ``s.k`` (or keeps its single block in
    registers, or rebuilds blocks on demand: ``lay.recompute``), the
    scalings to ``s.rho`` / ``s.gam``; returns
    ``(k_block, col_error)`` where ``k_block(r, c)`` reads block ``(r, c)``.
    """
    lay = p.lay
    t, d = lay.tile, lay.d
    neg_inf = jnp.full((), -jnp.inf, _F32)
    nv, mv = p.nv, p.mv
    denom = 2.0 * temp * (1.0 / nv + 1.0 / mv)
    log_prior = jnp.log(prior)
    log_corner = 0.5 * (jnp.log(nv * prior) + jnp.log(mv * prior))

    def logit(r, c):
        ri, ro, _ = p.rows(r)
        ci, co, _ = p.cols(c)
        xs, fxs, ys, gys = p.pts(p.x, r), p.pts(p.fx, r), p.pts(p.y, c), p.pts(p.gy, c)
        fwd = (fxs[0][:, None] - ys[0][None, :]) ** 2
        inv = (xs[0][:, None] - gys[0][None, :]) ** 2
        for a in range(1, d):
            fwd = fwd + (fxs[a][:, None] - ys[a][None, :]) ** 2
            inv = inv + (xs[a][:, None] - gys[a][None, :]) ** 2
        val = jnp.where(ri[:, None] & ci[None, :], -(fwd / nv + inv / mv) / denom, neg_inf)
        val = jnp.where(ri[:, None] & co[None, :], log_prior, val)
        val = jnp.where(ro[:, None] & ci[None, :], log_prior, val)
        return jnp.where(ro[:, None] & co[None, :], log_corner, val)

    def a_r(r):
        ri, ro, _ = p.rows(r)
        return jnp.where(ri, 1.0, jnp.where(ro, mv * frac, 0.0)).astype(_F32)

    def b_c(c):
        ci, co, _ = p.cols(c)
        return jnp.where(ci, 1.0, jnp.where(co, nv * frac, 0.0)).astype(_F32)

    # first column update from unit row scalings, in the log domain (online log-sum-exp)
    def column_log(c):
        _, co, cok = p.cols(c)

        def over_rows(r, carry):
            top, acc = carry
            blk = logit(r, c)
            new = jnp.maximum(top, jnp.max(blk, axis=0))
            shift = jnp.where(new == -jnp.inf, 0.0, new)
            acc = acc * jnp.exp(top - shift) + jnp.sum(jnp.exp(blk - shift[None, :]), axis=0)
            return new, acc

        top, acc = _loop(lay.n_rows, over_rows, (jnp.full((t,), -jnp.inf, _F32), _zeros(t)))
        shift = jnp.where(top == -jnp.inf, 0.0, top)
        lse = shift + jnp.log(jnp.where(cok, acc, jnp.ones_like(acc)))
        log_b = jnp.where(co, jnp.log(nv * frac), 0.0)
        s.log_c[_blk(c, t)] = jnp.where(cok, log_b - lse, neg_inf)
        s.gam[_blk(c, t)] = jnp.where(cok, 1.0, 0.0).astype(_F32)

    _each(lay.n_cols, column_log)
    _sync(lay)

    single = lay.single_block
    held = {}

    # rows scaled to unit maxima, then the exp domain (entries below `tiny` flushed)
    def q_block(r, c):
        return logit(r, c) + s.log_c[_blk(c, t)][None, :]

    def exp_block(r, c, top):
        shifted = q_block(r, c) - top[:, None]
        keep = shifted > _LOG_TINY
        return jnp.where(keep, jnp.exp(jnp.where(keep, shifted, 0.0)), 0.0)

    def row_init(r):
        _, _, rok = p.rows(r)
        top = _loop(lay.n_cols, lambda c, u: jnp.maximum(u, jnp.max(q_block(r, c), axis=1)),
                    jnp.full((t,), -jnp.inf, _F32))
        top = jnp.where(rok, top, 0.0)
        s.top[_blk(r, t)] = top

        def fill(c, acc):
            kb = exp_block(r, c, top)
            if single:
                held["k"] = kb
            elif lay.stores_k:
                s.k[_blk(r, t), _blk(c, t)] = kb
            return acc + jnp.sum(kb, axis=1)

        total = _loop(lay.n_cols, fill, _zeros(t))
        s.rho[_blk(r, t)] = _safe_div(a_r(r), total, rok)

    _each(lay.n_rows, row_init)
    _sync(lay)

    def k_block(r, c):
        if single:
            return held["k"]
        if lay.recompute:
            return exp_block(r, c, s.top[_blk(r, t)])
        return s.k[_blk(r, t), _blk(c, t)]

    def col_products(c):
        return _loop(lay.n_rows, lambda r, acc: acc + jnp.sum(
            s.rho[_blk(r, t)][:, None] * k_block(r, c), axis=0), _zeros(t))

    def sweep(_, carry):
        def col_update(c):
            s.gam[_blk(c, t)] = _safe_div(b_c(c), col_products(c), p.cols(c)[2])

        _each(lay.n_cols, col_update)
        _sync(lay)

        def row_update(r):
            total = _loop(lay.n_cols, lambda c, acc: acc + jnp.sum(
                k_block(r, c) * s.gam[_blk(c, t)][None, :], axis=1), _zeros(t))
            s.rho[_blk(r, t)] = _safe_div(a_r(r), total, p.rows(r)[2])

        _each(lay.n_rows, row_update)
        _sync(lay)
        return carry

    if sinkhorn_iters > 1:
        jax.lax.fori_loop(0, sinkhorn_iters - 1, sweep, 0)

    def col_error(c, err):
        dev = jnp.abs(s.gam[_blk(c, t)] * col_products(c) - b_c(c))
        return err + jnp.sum(jnp.where(p.cols(c)[2], dev, 0.0))

    return k_block, _loop(lay.n_cols, col_error, jnp.zeros((), _F32))


def _targets(p: _Pair, s: _Sinkhorn, k_block, out, *, uniform):
    """Virtual targets and weights of both directions from the balanced matrix.

    ``out = (tf, wf, tg, wg)``: refs of the forward targets ``(d, rows)`` and
    weights ``(rows,)`` and the backward ones; the current warps' values
    are ``p.fx`` / ``p.gy``.
    """
    lay = p.lay
    t, d = lay.tile, lay.d
    tf, wf, tg, wg = out
    nv = jnp.maximum(p.nv, 1.0)
    mv = jnp.maximum(p.mv, 1.0)

    def finish(i, mass, psum, cur, ins, valid, t_ref, w_ref):
        if uniform:
            for a in range(d):
                t_ref[a, _blk(i, t)] = jnp.where(ins, psum[a] + (1.0 - mass) * cur[a], 0.0)
            wt = jnp.where(ins, 1.0, 0.0).astype(_F32) / valid
        else:
            for a in range(d):
                t_ref[a, _blk(i, t)] = _safe_div(psum[a], mass, mass > 0)
            wt = jnp.where(ins, mass, 0.0) / valid
        w_ref[_blk(i, t)] = wt
        return jnp.max(wt)

    def forward(r, top):
        rid = _iota(t, r * t)
        rho = s.rho[_blk(r, t)]

        def over_cols(c, acc):
            cid = _iota(t, c * t)
            g = jnp.where(cid < lay.m, s.gam[_blk(c, t)], 0.0)
            kg = k_block(r, c) * g[None, :]
            ys = p.pts(p.y, c)
            return [acc[0] + jnp.sum(kg, axis=1)] + [
                acc[1 + a] + jnp.sum(kg * ys[a][None, :], axis=1) for a in range(d)]

        acc = _loop(lay.n_cols, over_cols, [_zeros(t)] * (d + 1))
        ins = (rid < lay.n) & (p.xm[_blk(r, t)] > 0)
        top_r = finish(r, rho * acc[0], [rho * v for v in acc[1:]], p.pts(p.fx, r), ins, nv,
                       tf, wf)
        return jnp.maximum(top, top_r)

    def backward(c, top):
        cid = _iota(t, c * t)
        gam = s.gam[_blk(c, t)]

        def over_rows(r, acc):
            rid = _iota(t, r * t)
            rk = jnp.where(rid < lay.n, s.rho[_blk(r, t)], 0.0)[:, None] * k_block(r, c)
            xs = p.pts(p.x, r)
            return [acc[0] + jnp.sum(rk, axis=0)] + [
                acc[1 + a] + jnp.sum(rk * xs[a][:, None], axis=0) for a in range(d)]

        acc = _loop(lay.n_rows, over_rows, [_zeros(t)] * (d + 1))
        ins = (cid < lay.m) & (p.ym[_blk(c, t)] > 0)
        top_c = finish(c, gam * acc[0], [gam * v for v in acc[1:]], p.pts(p.gy, c), ins, mv,
                       tg, wg)
        return jnp.maximum(top, top_c)

    top_f = _loop(lay.n_rows, forward, jnp.zeros((), _F32))
    top_g = _loop(lay.n_cols, backward, jnp.zeros((), _F32))
    if not uniform:  # weights below eps^2 of the largest are dropped, per direction
        _sync(lay)
        for w_ref, top, count in ((wf, top_f, lay.n_rows), (wg, top_g, lay.n_cols)):
            def flush(i, w_ref=w_ref, top=top):
                w = w_ref[_blk(i, t)]
                w_ref[_blk(i, t)] = jnp.where(w > _EPS2 * top, w, 0.0)
            _each(count, flush)
    _sync(lay)


def _store_corr(ref, p: _Pair, s: _Sinkhorn, k_block):
    lay = p.lay
    t = lay.tile

    def row(r):
        ri = (_iota(t, r * t) < lay.n)[:, None]
        rho = s.rho[_blk(r, t)]

        def col(c):
            ci = (_iota(t, c * t) < lay.m)[None, :]
            full = rho[:, None] * k_block(r, c) * s.gam[_blk(c, t)][None, :]
            ref[_blk(r, t), _blk(c, t)] = jnp.where(ri & ci, full, 0.0)

        _each(lay.n_cols, col)

    _each(lay.n_rows, row)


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


def _scratch_shapes(lay: _Layout):
    """Device-memory scratch of one pair: ``K`` (1 x 1 and unused when the matrix is a single
    block held in registers or is recomputed), ``rho``, ``gam``, the column logs, the row
    shifts."""
    f32 = functools.partial(jax.ShapeDtypeStruct, dtype=_F32)
    return [f32((lay.rows, lay.cols) if lay.stores_k else (1, 1)), f32((lay.rows,)),
            f32((lay.cols,)), f32((lay.cols,)), f32((lay.rows,))]


# ---- the E-step kernel (both M-step variants; the exact M-step solves in XLA) --------------

def _estep_kernel(lay: _Layout, *, sinkhorn_iters, uniform, with_corr):
    def kernel(x_ref, y_ref, fx_ref, gy_ref, xm_ref, ym_ref, s_ref, *outs):
        tf_ref, wf_ref, tg_ref, wg_ref, err_ref = outs[:5]
        s = _Sinkhorn(*outs[-5:])
        p = _make_pair(lay, x_ref, fx_ref, xm_ref, y_ref, gy_ref, ym_ref)
        k_block, err = _estep(p, s, temp=s_ref[0], prior=s_ref[1], frac=s_ref[2],
                              sinkhorn_iters=sinkhorn_iters)
        _targets(p, s, k_block, (tf_ref, wf_ref, tg_ref, wg_ref), uniform=uniform)
        err_ref[...] = _pack({(0,): err}, (8,))
        if with_corr:
            _store_corr(outs[5], p, s, k_block)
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
    lay = _Layout(n, m, d, t, rows, cols, not _use_interpret(config), config.recompute)
    kernel = _estep_kernel(lay, sinkhorn_iters=sinkhorn_iters, uniform=uniform_weights,
                           with_corr=with_corr)
    f32 = functools.partial(jax.ShapeDtypeStruct, dtype=_F32)
    out_shape = [f32((d, rows)), f32((rows,)), f32((d, cols)), f32((cols,)), f32((8,))]
    if with_corr:
        out_shape.append(f32((rows, cols)))
    out_shape += _scratch_shapes(lay)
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

def _fit_projection(g_ref, h_ref, k_ref, it, targ_ref, wt_ref, pts_ref, pm_ref, cur_ref,
                    sol_ref, w_ref, *, count, rows, sys_rows, lay, centre, scale, rot, bend):
    """Uniform-weight refit of one direction: ``sol = G_t targ + h_t``, then values and terms.

    Writes the kernel weights to ``w_ref`` and the new warp values to
    ``cur_ref`` (both ``(d, rows)``); returns ``(lin, trans, (data, bend, rot))``.
    """
    t, d = lay.tile, lay.d
    n_blocks, n_sol = rows // t, sys_rows // t

    # as tps.apply_projection: G_t is applied to the targets minus their mean over the valid
    # points, and the mean is added back to the translation
    def masked_sums(i, acc):
        on = pm_ref[_blk(i, t)] > 0
        return [acc[a] + jnp.sum(jnp.where(on, targ_ref[a, _blk(i, t)], 0.0))
                for a in range(d)] + [acc[d] + jnp.sum(jnp.where(on, 1.0, 0.0))]

    sums = _loop(n_blocks, masked_sums, [jnp.zeros((), _F32)] * (d + 1))
    mean = [sums[a] / jnp.maximum(sums[d], 1.0) for a in range(d)]

    def solve_block(q):
        def over(c, acc):
            g = g_ref[it, _blk(q, t), _blk(c, t)]
            return [acc[a] + jnp.sum(g * (targ_ref[a, _blk(c, t)] - mean[a])[None, :], axis=1)
                    for a in range(d)]
        acc = _loop(n_blocks, over, [_zeros(t)] * d)
        for a in range(d):
            sol_ref[a, _blk(q, t)] = acc[a] + h_ref[it, a, _blk(q, t)]

    _each(n_sol, solve_block)
    _sync(lay)
    # affine part: rows count .. count + d of the solution (static blocks)
    aff_s = [[jnp.zeros((), _F32)] * d for _ in range(d + 1)]
    for q in sorted({(count + e) // t for e in range(d + 1)}):
        sid = _iota(t, q * t)
        for e in range(d + 1):
            for a in range(d):
                aff_s[e][a] = aff_s[e][a] + jnp.sum(jnp.where(sid == count + e,
                                                              sol_ref[a, _blk(q, t)], 0.0))
    aff_s[0] = [aff_s[0][a] + mean[a] for a in range(d)]
    lin = [[aff_s[1 + b][g] / scale[b] for g in range(d)] for b in range(d)]
    trans = [aff_s[0][g] - sum((centre[b] / scale[b]) * aff_s[1 + b][g] for b in range(d))
             for g in range(d)]

    def kernel_weights(i):
        sid = _iota(t, i * t)
        return [jnp.where(sid < count, sol_ref[a, _blk(i, t)], 0.0) for a in range(d)]

    def values(r, carry):
        data, bend_sum = carry

        def over(c, acc):
            kb = k_ref[_blk(r, t), _blk(c, t)]
            w_c = kernel_weights(c)
            return [acc[g] + jnp.sum(kb * w_c[g][None, :], axis=1) for g in range(d)]

        kw = _loop(n_blocks, over, [_zeros(t)] * d)
        on = pm_ref[_blk(r, t)] > 0
        xs = [pts_ref[b, _blk(r, t)] for b in range(d)]
        w_r = kernel_weights(r)
        wt = wt_ref[_blk(r, t)]
        for g in range(d):
            aff_part = trans[g] + sum(xs[b] * lin[b][g] for b in range(d))
            v = kw[g] + jnp.where(on, aff_part, 0.0)
            res = v - targ_ref[g, _blk(r, t)]
            data = data + jnp.sum(wt * res * res)
            bend_sum = bend_sum + jnp.sum(w_r[g] * kw[g])
            cur_ref[g, _blk(r, t)] = v
            w_ref[g, _blk(r, t)] = w_r[g]
        return data, bend_sum

    data, bend_sum = _loop(n_blocks, values, (jnp.zeros((), _F32), jnp.zeros((), _F32)))
    rot_term = sum(rot[b] * sum((lin[b][g] - (1.0 if b == g else 0.0)) ** 2 for g in range(d))
                   for b in range(d))
    return lin, trans, (data, bend * bend_sum, rot_term)


def _anneal_kernel(lay: _Layout, *, sys_f, sys_g, n_iter, em_iter, sinkhorn_iters):
    total = n_iter * em_iter
    t, d = lay.tile, lay.d

    def kernel(x_ref, y_ref, xm_ref, ym_ref, fx0_ref, gy0_ref, kx_ref, ky_ref, gf_ref, hf_ref,
               gg_ref, hg_ref, sched_ref, p_ref,
               wf_ref, af_ref, wg_ref, ag_ref, corr_ref, cost_ref, trace_ref,
               fx_ref, gy_ref, tf_ref, tw_ref, tg_ref, tv_ref, solf_ref, solg_ref, *scratch):
        s = _Sinkhorn(*scratch)
        prior, frac = p_ref[0], p_ref[1]
        rot = [p_ref[2 + b] for b in range(d)]
        cen_f = [p_ref[5 + b] for b in range(d)]
        scl_f = [p_ref[8 + b] for b in range(d)]
        cen_g = [p_ref[11 + b] for b in range(d)]
        scl_g = [p_ref[14 + b] for b in range(d)]
        p = _make_pair(lay, x_ref, fx_ref, xm_ref, y_ref, gy_ref, ym_ref)

        def copy(src, dst, count):
            def one(i):
                for a in range(d):
                    dst[a, _blk(i, t)] = src[a, _blk(i, t)]
            _each(count, one)

        copy(fx0_ref, fx_ref, lay.n_rows)
        copy(gy0_ref, gy_ref, lay.n_cols)
        _sync(lay)

        def step(st, carry):
            it = st if em_iter == 1 else jax.lax.div(st, jnp.int32(em_iter))
            temp, bend = sched_ref[0, it], sched_ref[1, it]
            k_block, err = _estep(p, s, temp=temp, prior=prior, frac=frac,
                                  sinkhorn_iters=sinkhorn_iters)
            _targets(p, s, k_block, (tf_ref, tw_ref, tg_ref, tv_ref), uniform=True)

            @pl.when(st == total - 1)
            def _():
                _store_corr(corr_ref, p, s, k_block)

            lin_f, tr_f, cost_f = _fit_projection(
                gf_ref, hf_ref, kx_ref, it, tf_ref, tw_ref, x_ref, xm_ref, fx_ref, solf_ref,
                wf_ref, count=lay.n, rows=lay.rows, sys_rows=sys_f, lay=lay, centre=cen_f,
                scale=scl_f, rot=rot, bend=bend)
            lin_g, tr_g, cost_g = _fit_projection(
                gg_ref, hg_ref, ky_ref, it, tg_ref, tv_ref, y_ref, ym_ref, gy_ref, solg_ref,
                wg_ref, count=lay.m, rows=lay.cols, sys_rows=sys_g, lay=lay, centre=cen_g,
                scale=scl_g, rot=rot, bend=bend)
            _sync(lay)
            costs = cost_f + cost_g

            def store_trace():
                vals = {(i,): costs[i] for i in range(6)}
                vals[(6,)] = err
                trace_ref[it, :] = _pack(vals, (8,))

            if em_iter == 1:
                store_trace()
            else:
                pl.when(jax.lax.rem(st, jnp.int32(em_iter)) == em_iter - 1)(store_trace)

            @pl.when(st == total - 1)
            def _():
                for ref, lin, tr in ((af_ref, lin_f, tr_f), (ag_ref, lin_g, tr_g)):
                    vals = {(0, g): tr[g] for g in range(d)}
                    vals.update({(1 + b, g): lin[b][g] for b in range(d) for g in range(d)})
                    ref[...] = _pack(vals, (4, 4))
                cost_ref[...] = _pack({(i,): costs[i] for i in range(6)}, (8,))

            return carry

        jax.lax.fori_loop(0, total, step, 0)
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
    lay = _Layout(n, m, d, tile, rows, cols, not _use_interpret(config), config.recompute)
    kernel = _anneal_kernel(lay, sys_f=sys_rf, sys_g=sys_rg, n_iter=n_iter, em_iter=em_iter,
                            sinkhorn_iters=sinkhorn_iters)
    f32 = functools.partial(jax.ShapeDtypeStruct, dtype=_F32)
    out_shape = [f32((d, rows)), f32((4, 4)), f32((d, cols)), f32((4, 4)), f32((rows, cols)),
                 f32((8,)), f32((t_rows, 8))]
    out_shape += [f32((d, rows)), f32((d, cols)), f32((d, rows)), f32((rows,)), f32((d, cols)),
                  f32((cols,)), f32((d, sys_rf)), f32((d, sys_rg))] + _scratch_shapes(lay)
    outs = _call(kernel, tuple(out_shape), config, "tps_rpm_bij_uniform_anneal")(
        _pad_t(x_nd, rows), _pad_t(y_md, cols), _pad_v(x_mask_n, rows), _pad_v(y_mask_m, cols),
        _pad_t(fx0_nd, rows), _pad_t(gy0_md, cols), _pad_m(sys_f.k_NN, rows, rows),
        _pad_m(sys_g.k_NN, cols, cols), gf, hf, gg, hg, sched, pvec)
    wf, af, wg, ag, corr, cost, trace = outs[:7]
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
