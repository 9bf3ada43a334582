r"""Batched bidirectional TPS-RPM: one or many test clouds against a bank of demonstrations.

The demonstration clouds of a task are known long before a test cloud
arrives.  :func:`prepare_demos` pads nothing and guesses nothing: it takes
the clouds already padded to one bucket size (see :func:`tpsn_jax.clouds.pad_clouds`) and
computes everything of the registration that depends on a demonstration
alone, once:

* the TPS system of each demonstration (kernel Gram matrix, the affine rows
  in centred coordinates and the interpolation matrix ``Z R`` of
  :mod:`tpsn_jax._src.tps`, which costs a ``(n + d + 1)``-square solve);
* the extent and median the initial affine map uses.

:func:`register_to_demos` then registers one test cloud against all of them
(the test cloud's own TPS system and statistics are computed once and shared
by every demonstration), and :func:`register_many` a batch of test clouds
against all of them.  Both run exactly the annealing loop of
:func:`tpsn_jax.tps_rpm_bij` (same conventions, same defaults, same
result up to float rounding; ``tests/test_batch.py`` holds them to it), with
the rotation coefficients fixed at preparation time because the systems
depend on them.

The traceable cores (:func:`register_to_demos_core`,
:func:`register_many_core`) take validated arrays, so a caller can ``jit``
them with its own static arguments.  Clouds of different sizes share a
compiled program when padded to the same bucket (:func:`tpsn_jax.clouds.bucket_size`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import anneal, tps, validate
from tpsn_jax._src.linalg import loglinspace

@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DemoBank:
    """Per-demonstration precomputation of the bidirectional registration (a pytree).

    Attributes:
      x_knd: ``(k, n, d)`` padded demonstration clouds.
      mask_kn: ``(k, n)`` bool, False on padding.
      sys_k: :class:`tpsn_jax._src.tps.TPSSystem` with a leading ``k`` axis.
      ext_kd: ``(k, d)`` per-axis extent of each cloud.
      med_kd: ``(k, d)`` per-axis median of each cloud.
      rot_d: ``(d,)`` rotation coefficients the systems were built with.
      bends_t: ``(t,)`` bend schedule of a uniform-weight bank, else None.
      proj_k: uniform-weight banks: per demonstration and iteration the fit
        as an affine map of the targets (:func:`tpsn_jax._src.tps.tps_projection`),
        ``((k, t, n + d + 1, n), (k, t, n + d + 1, d))``; else None.
    """

    x_knd: jax.Array
    mask_kn: jax.Array
    sys_k: tps.TPSSystem
    ext_kd: jax.Array
    med_kd: jax.Array
    rot_d: jax.Array
    bends_t: Optional[jax.Array] = None
    proj_k: Optional[tuple] = None

    @property
    def num_demos(self) -> int:
        """Number of demonstrations ``k``."""
        return self.x_knd.shape[0]


def projections(system, mask_n, bends_t):
    """Uniform-weight fit maps of one cloud for every bend of a schedule (traceable)."""
    dt = system.k_NN.dtype
    wt_n = mask_n.astype(dt) / jnp.maximum(jnp.sum(mask_n.astype(dt)), 1.0)
    return jax.vmap(tps.tps_projection, in_axes=(None, None, 0))(system, wt_n, bends_t)


def prepare_demos_core(x_knd, mask_kn, rot_d, bends_t=None) -> DemoBank:
    """Traceable core of :func:`prepare_demos` (validated arrays; ``bends_t`` for uniform)."""
    sys_k = jax.vmap(tps.prepare_tps_system, in_axes=(0, 0, None))(x_knd, mask_kn, rot_d)
    ext_kd, med_kd = jax.vmap(anneal.cloud_stats)(x_knd, mask_kn)
    proj_k = None
    if bends_t is not None:
        proj_k = jax.vmap(projections, in_axes=(0, 0, None))(sys_k, mask_kn, bends_t)
    return DemoBank(x_knd, mask_kn, sys_k, ext_kd, med_kd, rot_d, bends_t, proj_k)


_prepare_jit = jax.jit(prepare_demos_core)


def _row_masks(mask, shape, name: str, rows: str):
    """Checks a ``(b, n)`` boolean mask (None: all True); no row may be all False."""
    if mask is None:
        return jnp.ones(shape, bool)
    marr = validate._as_array(mask, name)
    if tuple(marr.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(marr.shape)}")
    if not (marr.dtype == jnp.bool_ or jnp.issubdtype(marr.dtype, jnp.integer)):
        raise TypeError(f"{name} must be boolean, got dtype {marr.dtype}")
    mask_bn = jnp.asarray(marr).astype(bool)
    if validate.is_concrete(mask_bn) and not bool(np.all(np.any(np.asarray(mask_bn), 1))):
        empty = np.flatnonzero(~np.any(np.asarray(mask_bn), axis=1))[:5].tolist()
        raise ValueError(f"{name} is all False for {rows} {empty}")
    return mask_bn


def prepare_demos(x, mask=None, *, rot_coef=None, uniform_weights=False, n_iter=20,
                  bend_init=0.1, bend_final=1e-4) -> DemoBank:
    """Precomputes the demonstration-only part of bidirectional TPS-RPM.

    Args:
      x: ``(k, n, d)`` demonstration clouds padded to one length ``n``
        (:func:`tpsn_jax.clouds.pad_clouds`), ``d`` in {2, 3}, e.g. metres.
      mask: ``(k, n)`` bool, False on padded rows (default all True); every
        demonstration needs at least one valid point.
      rot_coef: scalar or ``(d,)`` rotation coefficients (default the
        reference's ``(1e-4, 1e-4, 1e-1)`` in 3-D, ``(1e-4, 1e-4)`` in 2-D), as in
        :func:`tpsn_jax.tps_rpm_bij`.
      uniform_weights: build a uniform-weight bank: registrations against it
        use the M-step of :func:`tpsn_jax._src.anneal.uniform_targets` (every
        point weight ``1/n``, the reference GPU path's approximation), whose
        fits are precomputed here for each demonstration and iteration, so
        that no linear system is solved per iteration.  The bend schedule is
        then fixed by ``n_iter``, ``bend_init`` and ``bend_final`` (they are
        only used when ``uniform_weights`` is True).  Memory:
        ``k * n_iter * (n + d + 1) * (n + d)`` floats.

    Returns:
      A :class:`DemoBank`.

    >>> import numpy as np
    >>> from tpsn_jax import clouds
    >>> x, m, _ = clouds.pad_clouds([np.random.default_rng(0).uniform(size=(n, 3)) for n in (20, 25)])
    >>> prepare_demos(x, m).x_knd.shape
    (2, 32, 3)
    """
    arr = validate._as_array(x, "x")
    if arr.ndim != 3 or arr.shape[-1] not in (2, 3) or 0 in arr.shape:
        raise ValueError(f"x must be a non-empty (k, n, d) array with d in (2, 3), "
                         f"got shape {tuple(arr.shape)}")
    k, n, d = arr.shape
    dt = validate.float_dtype(arr, "x")
    x_knd = jnp.asarray(arr, dt)
    validate._check_finite(x_knd, "x")
    mask_kn = _row_masks(mask, (k, n), "mask", "demonstrations")
    rot_d = validate.rot_coef(anneal.default_rot(d) if rot_coef is None else rot_coef, d, dt)
    bends_t = None
    if uniform_weights:
        n_iter = validate.count(n_iter, "n_iter")
        b0, b1 = validate.schedule(bend_init, bend_final, "bend", dt)
        bends_t = loglinspace(b0, b1, n_iter)
    return _prepare_jit(x_knd, mask_kn, rot_d, bends_t)


def register_to_demos_core(bank: DemoBank, y_md, y_mask_m, params: anneal.RPMParams, *,
                           n_iter: int, em_iter: int, sinkhorn_iters: int
                           ) -> anneal.RegistrationResult:
    """Traceable core of :func:`register_to_demos`; ``params.rot_d`` must be ``bank.rot_d``."""
    sys_g = tps.prepare_tps_system(y_md, y_mask_m, params.rot_d)
    y_stats = anneal.cloud_stats(y_md, y_mask_m)
    uniform = bank.proj_k is not None
    proj_g = projections(sys_g, y_mask_m, bank.bends_t) if uniform else None

    def one(x_nd, x_mask_n, sys_f, ext_d, med_d, proj_f):
        return anneal.tps_rpm_core(x_nd, y_md, x_mask_n, y_mask_m, params, None, n_iter=n_iter,
                                   em_iter=em_iter, sinkhorn_iters=sinkhorn_iters,
                                   bidirectional=True, sys_f=sys_f, sys_g=sys_g,
                                   x_stats=(ext_d, med_d), y_stats=y_stats,
                                   uniform_weights=uniform, proj_f=proj_f, proj_g=proj_g)

    return jax.vmap(one)(bank.x_knd, bank.mask_kn, bank.sys_k, bank.ext_kd, bank.med_kd,
                         bank.proj_k)


def register_many_core(bank: DemoBank, y_bmd, y_mask_bm, params: anneal.RPMParams, *,
                       n_iter: int, em_iter: int, sinkhorn_iters: int
                       ) -> anneal.RegistrationResult:
    """Traceable core of :func:`register_many` (leading axes ``(b, k)`` on the result)."""
    def one_test(y_md, y_mask_m):
        return register_to_demos_core(bank, y_md, y_mask_m, params, n_iter=n_iter,
                                      em_iter=em_iter, sinkhorn_iters=sinkhorn_iters)

    return jax.vmap(one_test)(y_bmd, y_mask_bm)


_STATIC = ("n_iter", "em_iter", "sinkhorn_iters")
_to_demos_jit = jax.jit(register_to_demos_core, static_argnames=_STATIC)
_many_jit = jax.jit(register_many_core, static_argnames=_STATIC)


def _bank_chunk_call(counts):
    """``register_to_demos_core`` on a shard of the bank (demonstrations split, test replicated)."""
    def run(x_knd, mask_kn, sys_k, ext_kd, med_kd, proj_k, rot_d, bends_t, y_md, y_mask_m,
            params):
        bank = DemoBank(x_knd, mask_kn, sys_k, ext_kd, med_kd, rot_d, bends_t, proj_k)
        return register_to_demos_core(bank, y_md, y_mask_m, params, **counts)
    return run


@functools.lru_cache(maxsize=32)
def _sharded_to_demos(mesh, counts_items):
    from tpsn_jax._src import sharding

    return sharding.sharded_vmap(_bank_chunk_call(dict(counts_items)), mesh, batched=True,
                                 in_axes=(0, 0, 0, 0, 0, 0, None, None, None, None, None))


def _many_chunk_call(counts):
    def run(y_bmd, y_mask_bm, bank, params):
        return register_many_core(bank, y_bmd, y_mask_bm, params, **counts)
    return run


@functools.lru_cache(maxsize=32)
def _sharded_many(mesh, counts_items):
    from tpsn_jax._src import sharding

    return sharding.sharded_vmap(_many_chunk_call(dict(counts_items)), mesh, batched=True,
                                 in_axes=(0, 0, None, None))


def _validated(bank, y, y_mask, kw, batched: bool):
    if not isinstance(bank, DemoBank):
        raise TypeError(f"bank must be a DemoBank (from prepare_demos), got {type(bank).__name__}")
    arr = validate._as_array(y, "y")
    want = 3 if batched else 2
    if arr.ndim != want:
        shape = "(b, m, d)" if batched else "(m, d)"
        raise ValueError(f"y must be {shape}, got shape {tuple(arr.shape)}")
    d = bank.x_knd.shape[-1]
    dt = bank.x_knd.dtype
    first = arr[0] if batched else arr
    if first.shape[-1] != d:
        raise ValueError(f"y must have the demonstrations' dimension {d}, got shape "
                         f"{tuple(arr.shape)}")
    x0 = bank.x_knd[0]
    _, y0, _, ym0, params, counts = anneal.validate_rpm_args(
        x0, jnp.asarray(first, dt), bank.mask_kn[0], None if y_mask is None or batched
        else y_mask, kw["n_iter"], kw["em_iter"], kw["bend_init"], kw["bend_final"],
        kw["temp_init"], kw["temp_final"], bank.rot_d, kw["outlier_prior"],
        kw["outlier_frac"], kw["sinkhorn_iters"])
    if bank.proj_k is not None:
        bends_t = loglinspace(params.bend_init, params.bend_final, counts["n_iter"])
        if bends_t.shape != bank.bends_t.shape or not bool(
                jnp.allclose(bends_t, bank.bends_t, rtol=1e-6)):
            raise ValueError("n_iter, bend_init and bend_final must match the uniform-weight "
                             f"bank's schedule ({bank.bends_t.shape[0]} iterations from "
                             f"{float(bank.bends_t[0])} to {float(bank.bends_t[-1])})")
    if not batched:
        return y0, ym0, params, counts
    y_bmd = validate.array(arr, "y", ndim=3, dtype=dt)
    b, m = y_bmd.shape[:2]
    y_mask_bm = _row_masks(y_mask, (b, m), "y_mask", "test clouds")
    return y_bmd, y_mask_bm, params, counts


_DEFAULTS = dict(n_iter=20, em_iter=1, bend_init=0.1, bend_final=1e-4, temp_init=0.01,
                 temp_final=1e-4, outlier_prior=0.1, outlier_frac=1e-2, sinkhorn_iters=10)


def register_to_demos(bank: DemoBank, y, *, y_mask=None, n_iter=20, em_iter=1, bend_init=0.1,
                      bend_final=1e-4, temp_init=0.01, temp_final=1e-4, outlier_prior=0.1,
                      outlier_frac=1e-2, sinkhorn_iters=10, mesh=None, fused=False,
                      fused_config=None) -> anneal.RegistrationResult:
    """Bidirectional TPS-RPM of every demonstration of ``bank`` onto one test cloud.

    The same registration as ``tps_rpm_bij(bank.x_knd[i], y, x_mask=bank.mask_kn[i],
    rot_coef=bank.rot_d, ...)`` for each ``i``, with the demonstrations' systems
    taken from the bank and the test cloud's computed once for all of them.

    Args:
      bank: a :class:`DemoBank` (:func:`prepare_demos`).
      y: ``(m, d)`` test cloud, same units as the demonstrations.
      y_mask: ``(m,)`` bool, False on padded rows.
      n_iter, em_iter, bend_init, bend_final, temp_init, temp_final, outlier_prior,
        outlier_frac, sinkhorn_iters: as in :func:`tpsn_jax.tps_rpm_bij`.
      mesh: optional 1-D device mesh (:func:`tpsn_jax.batch_mesh`): the
        demonstrations are split across its devices, the test cloud is
        replicated; results equal the single-device call.
      fused: run on the fused Pallas GPU kernels (:mod:`tpsn_jax._src.fused`:
        a float32 bank, clouds of at most 256 points, no ``mesh``; gradients
        through the pure-JAX loop; interpret mode, slow, off a GPU).
      fused_config: optional :class:`tpsn_jax._src.fused.FusedConfig`.

    Returns:
      A :class:`RegistrationResult` whose fields have a leading ``k`` axis
      (``result.total_cost`` is ``(k,)``: the demonstration-selection score).
    """
    kw = dict(n_iter=n_iter, em_iter=em_iter, bend_init=bend_init, bend_final=bend_final,
              temp_init=temp_init, temp_final=temp_final, outlier_prior=outlier_prior,
              outlier_frac=outlier_frac, sinkhorn_iters=sinkhorn_iters)
    if fused:
        if mesh is not None:
            raise ValueError("mesh is not supported with fused=True")
        from tpsn_jax._src import fused as fused_kernels  # noqa: PLC0415 (imports this module)
        return fused_kernels.register_to_demos_fused(bank, y, y_mask=y_mask, config=fused_config,
                                                     **kw)
    y_md, y_mask_m, params, counts = _validated(bank, y, y_mask, kw, batched=False)
    if mesh is not None:
        run = _sharded_to_demos(mesh, tuple(sorted(counts.items())))
        return run(bank.x_knd, bank.mask_kn, bank.sys_k, bank.ext_kd, bank.med_kd, bank.proj_k,
                   bank.rot_d, bank.bends_t, y_md, y_mask_m, params)
    return _to_demos_jit(bank, y_md, y_mask_m, params, **counts)


def register_many(bank: DemoBank, y, *, y_mask=None, n_iter=20, em_iter=1, bend_init=0.1,
                  bend_final=1e-4, temp_init=0.01, temp_final=1e-4, outlier_prior=0.1,
                  outlier_frac=1e-2, sinkhorn_iters=10, mesh=None, fused=False,
                  fused_config=None) -> anneal.RegistrationResult:
    """:func:`register_to_demos` for a batch of test clouds: ``(b, m, d)`` -> ``(b, k)`` results.

    Args:
      bank: a :class:`DemoBank`.
      y: ``(b, m, d)`` test clouds padded to one length (:func:`tpsn_jax.clouds.pad_clouds`).
      y_mask: ``(b, m)`` bool, False on padded rows.
      n_iter, em_iter, bend_init, bend_final, temp_init, temp_final, outlier_prior,
        outlier_frac, sinkhorn_iters: as in :func:`tpsn_jax.tps_rpm_bij`.
      mesh: optional 1-D device mesh: the test clouds are split across its
        devices, the bank is replicated; results equal the single-device call.
      fused, fused_config: as in :func:`register_to_demos`.

    Returns:
      A :class:`RegistrationResult` with leading ``(b, k)`` axes.
    """
    kw = dict(n_iter=n_iter, em_iter=em_iter, bend_init=bend_init, bend_final=bend_final,
              temp_init=temp_init, temp_final=temp_final, outlier_prior=outlier_prior,
              outlier_frac=outlier_frac, sinkhorn_iters=sinkhorn_iters)
    if fused:
        if mesh is not None:
            raise ValueError("mesh is not supported with fused=True")
        from tpsn_jax._src import fused as fused_kernels  # noqa: PLC0415 (imports this module)
        return fused_kernels.register_many_fused(bank, y, y_mask=y_mask, config=fused_config,
                                                 **kw)
    y_bmd, y_mask_bm, params, counts = _validated(bank, y, y_mask, kw, batched=True)
    if mesh is not None:
        run = _sharded_many(mesh, tuple(sorted(counts.items())))
        return run(y_bmd, y_mask_bm, bank, params)
    return _many_jit(bank, y_bmd, y_mask_bm, params, **counts)
