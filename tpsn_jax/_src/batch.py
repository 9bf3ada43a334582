r"""A precomputed bank of demonstration systems for bidirectional TPS-RPM (internal).

:class:`DemoBank` holds what the registration of many test clouds against
fixed demonstrations needs from each demonstration alone (its TPS system,
extent and median, and for uniform-weight banks the per-iteration fit
projections), so the fused kernels and internal callers compute them once.
:func:`register_to_demos_core` and :func:`register_many_core` run exactly the
annealing loop of ``tps_rpm_core(..., bidirectional=True)`` on it (same
result up to float rounding).  The public API batches through
``tpsn_jax.register(..., batch="sources" | "product")``, where ``vmap``
computes each cloud's system once per call.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from tpsn_jax._src import anneal, tps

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


def register_to_demos_core(bank: DemoBank, y_md, y_mask_m, params: anneal.RPMParams, *,
                           n_iter: int, em_iter: int, sinkhorn_iters: int
                           ) -> anneal.CoreResult:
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
                       ) -> anneal.CoreResult:
    """Traceable core of :func:`register_many` (leading axes ``(b, k)`` on the result)."""
    def one_test(y_md, y_mask_m):
        return register_to_demos_core(bank, y_md, y_mask_m, params, n_iter=n_iter,
                                      em_iter=em_iter, sinkhorn_iters=sinkhorn_iters)

    return jax.vmap(one_test)(y_bmd, y_mask_bm)
