"""The registration methods the simulated tasks compare: one table, the core's names.

Every sim module (episodes, experiment, tuning, curved_table) and the CLI name
a method as the core does (``"tps-rpm"``, ``"tps-rpm-then-tpsn"``,
``"tps-rpma"``, ``"tpsn-rpm"``: :func:`tpsn_jax.register`'s ``method``) and
register through :func:`register`.  :data:`HYPER` lists each method's own
hyper-parameters (beyond the point-matching ones every method shares), and
:data:`DEFAULTS` the metre-scale defaults of the insertion scene.  Result files
written before this table named methods with underscores (``"tps_rpm"``);
:func:`canonical_names` converts them on load.
"""

from __future__ import annotations

METHODS = ("tps-rpm", "tps-rpm-then-tpsn", "tps-rpma", "tpsn-rpm")
LABELS = {"tps-rpm": "TPS-RPM", "tps-rpm-then-tpsn": "TPS-RPM then TPSN", "tps-rpma": "TPS-RPMA",
          "tpsn-rpm": "TPSN-RPM"}
# point-matching hyper-parameters every method takes (temperatures in m^2, bends in TPS units)
POINT_HYPER = ("temp_init", "temp_final", "bend_init", "bend_final", "outlier_prior", "rot_coef")
# each method's own hyper-parameters
HYPER = {"tps-rpm": (), "tps-rpm-then-tpsn": ("beta",), "tps-rpma": ("eps",),
         "tpsn-rpm": ("normal_temp_init", "normal_temp_final", "beta_init", "beta_final")}
# whether the method registers normals too
USES_NORMALS = {m: m != "tps-rpm" for m in METHODS}
# default hyper-parameters per method (metre-scale scene; temperatures in m^2)
DEFAULTS = {
    "tps-rpm": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4),
    "tps-rpm-then-tpsn": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4,
                              beta=1e-2),
    "tps-rpma": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4, eps=0.01),
    "tpsn-rpm": dict(temp_init=0.01, temp_final=1e-4, bend_init=0.1, bend_final=1e-4,
                     normal_temp_init=0.5, normal_temp_final=0.05, beta_init=1e-4,
                     beta_final=1e-2),
}
_LEGACY = {m.replace("-", "_"): m for m in METHODS}


def check(method: str) -> str:
    """``method`` if it is one of :data:`METHODS`; a ``ValueError`` naming it otherwise."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return method


def register(method: str, x, y, x_sites=None, x_normals=None, y_sites=None, y_normals=None, *,
             x_mask=None, y_mask=None, x_normal_mask=None, y_normal_mask=None,
             grad_mode: str | None = None, normal_weights=None, **kw):
    """Registers ``x`` onto ``y`` with ``method`` in metre units; returns the forward warp.

    Args:
      method: one of :data:`METHODS`.
      x, y: ``(n, 3)`` / ``(m, 3)`` source and target points (metres).
      x_sites, x_normals, y_sites, y_normals: normal sites and unit normals
        (``(k, 3)`` / ``(l, 3)``); ignored by ``"tps-rpm"``.
      x_mask, y_mask, x_normal_mask, y_normal_mask: optional bool masks
        (False on padding) of the points and normal sites.
      grad_mode: ``None`` for the plain anneal; ``"unroll"``, ``"remat"`` or
        ``"implicit"`` (:class:`tpsn_jax.Config`) for ``"tps-rpm"`` /
        ``"tpsn-rpm"`` (the other two methods are differentiated through their
        plain anneal).
      normal_weights: optional ``(k,)`` fit weights of the source normals
        (``"tpsn-rpm"`` with a ``grad_mode`` only; 1 = the paper's weighting).
      **kw: any :class:`tpsn_jax.Config` / :class:`tpsn_jax.Params` field (no
        defaults are added here: see :data:`DEFAULTS`).

    Returns:
      The forward warp (``Registration.warp``).
    """
    import tpsn_jax as tj

    check(method)
    if normal_weights is not None and (method != "tpsn-rpm" or grad_mode is None):
        raise ValueError("normal_weights needs method='tpsn-rpm' and a grad_mode")
    source = tj.Cloud.create(x, mask=x_mask)
    target = tj.Cloud.create(y, mask=y_mask)
    if method != "tps-rpm":
        if any(a is None for a in (x_sites, x_normals, y_sites, y_normals)):
            raise ValueError(f"method {method!r} needs x_sites, x_normals, y_sites and y_normals")
        source = tj.Cloud.create(x, x_normals, sites=x_sites, mask=x_mask,
                                 normal_mask=x_normal_mask)
        target = tj.Cloud.create(y, y_normals, sites=y_sites, mask=y_mask,
                                 normal_mask=y_normal_mask)
    mode = grad_mode if method in ("tps-rpm", "tpsn-rpm") and grad_mode is not None else "unroll"
    if normal_weights is not None:
        return _weighted_tpsn_rpm(source, target, mode, normal_weights, kw)
    return tj.register(source, target, method=method, normalize=False, pad=False,
                       grad_mode=mode, **kw).warp


def _weighted_tpsn_rpm(source, target, grad_mode, normal_weights, kw):
    """TPSN-RPM with per-source-normal fit weights (differentiable in them), in metres."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tpsn_jax as tj
    from tpsn_jax._src import normal_anneal, solve

    from tpsn_jax._src.boundary import _settings

    config, params = _settings(tj.Config(method="tpsn-rpm", normalize=False, grad_mode=grad_mode),
                               None, kw, source.dim, source.points.dtype)
    # checked on the value before it can be staged: a concrete array closed over by a jitted
    # caller becomes a tracer once jnp touches it
    if not isinstance(normal_weights, jax.core.Tracer) and bool(
            np.any(np.asarray(normal_weights) < 0)):
        raise ValueError("normal_weights must be >= 0")
    weights = jnp.asarray(normal_weights, source.points.dtype)
    if weights.shape != source.sites.shape[:1]:
        raise ValueError(f"normal_weights must be ({source.sites.shape[0]},), got {weights.shape}")
    res = normal_anneal.tpsn_rpm_core(
        source.points, target.points, source.sites, source.normals, target.sites, target.normals,
        source.mask, target.mask, source.normal_mask, target.normal_mask,
        solve._rpm_params(params), solve._normal_params(params),
        n_iter=config.iterations, em_iter=config.em_iter, sinkhorn_iters=config.sinkhorn_iters,
        sign_invariant=config.sign_invariant, remat=grad_mode == "remat",
        normal_scale=config.normal_scale, normal_weight_k=weights)
    return res.f


def canonical_names(data):
    """A copy of a loaded result (dicts, lists) with old underscored method names hyphenated.

    Every string (key or value) equal to an old name (``"tps_rpm"``,
    ``"tps_rpm_then_tpsn"``, ``"tps_rpma"``, ``"tpsn_rpm"``), or a
    ``/``-separated key with one as a part (``"protocol/tps_rpm"``), gets the
    method's name in :data:`METHODS`; everything else is kept.
    """
    if isinstance(data, dict):
        return {canonical_names(k): canonical_names(v) for k, v in data.items()}
    if isinstance(data, list):
        return [canonical_names(v) for v in data]
    if isinstance(data, tuple):
        return tuple(canonical_names(v) for v in data)
    if isinstance(data, str):
        return "/".join(_LEGACY.get(part, part) for part in data.split("/"))
    return data
