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
             grad_mode: str | None = None, normal_weights=None, **kw):
    """Registers ``x`` onto ``y`` with ``method``; returns the forward warp (a spline).

    Args:
      method: one of :data:`METHODS`.
      x, y: ``(n, 3)`` / ``(m, 3)`` source and target points.
      x_sites, x_normals, y_sites, y_normals: normal sites and unit normals
        (``(k, 3)`` / ``(l, 3)``); ignored by ``"tps-rpm"``.
      grad_mode: ``None`` for the plain anneal; ``"unroll"``, ``"remat"`` or
        ``"implicit"`` for the differentiable twin of ``"tps-rpm"`` /
        ``"tpsn-rpm"`` (:mod:`tpsn_jax._src.implicit`; the other two methods
        are differentiated through their plain anneal).
      normal_weights: optional ``(k,)`` fit weights of the source normals
        (``"tpsn-rpm"`` with a ``grad_mode`` only).
      **kw: the method's keyword arguments as the core takes them (no
        defaults are added here: see :data:`DEFAULTS`), masks included.

    Returns:
      The forward warp ``f`` of the result.
    """
    import tpsn_jax as tj
    from tpsn_jax._src import implicit

    check(method)
    if normal_weights is not None and (method != "tpsn-rpm" or grad_mode is None):
        raise ValueError("normal_weights needs method='tpsn-rpm' and a grad_mode")
    normals = (x_sites, x_normals, y_sites, y_normals)
    if method == "tps-rpm":
        if grad_mode is not None:
            return implicit.tps_rpm_grad(x, y, grad_mode=grad_mode, **kw).f
        return tj.tps_rpm(x, y, **kw).f
    if any(a is None for a in normals):
        raise ValueError(f"method {method!r} needs x_sites, x_normals, y_sites and y_normals")
    if method == "tpsn-rpm":
        if grad_mode is not None:
            return implicit.tpsn_rpm_grad(x, y, *normals, grad_mode=grad_mode,
                                          normal_weights=normal_weights, **kw).f
        return tj.tpsn_rpm(x, y, *normals, **kw).f
    if method == "tps-rpm-then-tpsn":
        return tj.tps_rpm_then_tpsn(x, y, *normals, **kw).f
    return tj.tps_rpma(x, y, *normals, **kw).f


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
