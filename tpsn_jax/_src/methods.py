"""The named registration algorithms with their paper and lfd semantics (expert layer).

Each function is :func:`tpsn_jax.register` with its method fixed and the
reference's units: ``normalize=False`` (lfd's defaults are for metre-scale
scenes, temperatures in m^2) and no size buckets unless asked for.  They take
``(n, d)`` arrays or :class:`~tpsn_jax.Cloud` s (masks and normals live in the
cloud), a :class:`~tpsn_jax.Params` and any :class:`~tpsn_jax.Config` or
:class:`~tpsn_jax.Params` field by keyword, and return a
:class:`~tpsn_jax.Registration`.  Inside a JAX transform they run
:func:`tpsn_jax.solve` in the caller's program.
"""

from __future__ import annotations

from typing import Optional

from tpsn_jax._src.boundary import check_overrides, register
from tpsn_jax._src.config import Config, Params
from tpsn_jax._src.register import Registration

_ARGS = r"""
    Args:
      source: the source (demonstration): ``(n, d)`` points, ``d`` in {{2, 3}},
        e.g. metres, or a :class:`~tpsn_jax.Cloud` (with its mask{normals}); a
        list, ``(b, n, d)`` array or batched cloud when ``batch`` batches it.
      target: the target (test) cloud in the same units, likewise.
      params: a :class:`~tpsn_jax.Params` (default
        ``Params.default({method!r}, d)``: lfd's values).
      config: a :class:`~tpsn_jax.Config`, used as given with its method set
        to {method!r} (default ``Config(method={method!r}, normalize=False)``).
      batch, pad, buckets, mesh{log_prior}: as in :func:`tpsn_jax.register`.
      **overrides: any :class:`~tpsn_jax.Config` or :class:`~tpsn_jax.Params`
        field by name (``n_iter=``, ``bend_init=``, ``temp_final=``,
        ``grad_mode="remat"``, ``normalize=True`` ...).

    Returns:
      A :class:`~tpsn_jax.Registration`."""


def _run(method, source, target, params, config, overrides, **kw) -> Registration:
    caller = method.replace("-", "_")
    call_args = ("params", "config", "batch", "pad", "buckets", "mesh") + (
        ("log_prior",) if "log_prior" in kw else ())
    check_overrides(overrides, caller, call_args)
    if "method" in overrides:
        raise TypeError(f"this function runs method {method!r}; use tpsn_jax.register(method=...) "
                        "for another")
    if config is None:
        config = Config(method=method, normalize=bool(overrides.pop("normalize", False)))
    elif not isinstance(config, Config):
        raise TypeError(f"config must be a tpsn_jax.Config or None, got {type(config).__name__}")
    else:
        config = config.replace(method=method)
    return register(source, target, config, params, **kw, **overrides)


def tps_rpm(source, target, params: Optional[Params] = None, *, config: Optional[Config] = None,
            batch: Optional[str] = None, pad: bool = False, buckets=None, log_prior=None,
            mesh=None, **overrides) -> Registration:
    """TPS-RPM (Chui and Rangarajan), one direction, with the reference's conventions.

    Registers ``source`` onto ``target``: each E-step computes
    ``p_ij = exp(-|f(x_i) - y_j|^2 / (2 T))`` and balances it with outliers,
    each M-step refits ``f`` to the soft targets (every convention:
    :mod:`tpsn_jax._src.anneal`).  ``inverse`` is None; ``cost`` has 3 terms
    ``[data, bend, rot]``.  In 2-D the reference kernel is 4 times ours: pass
    the reference's bend values divided by 4 to reproduce it.
    """
    return _run("tps-rpm", source, target, params, config, overrides, batch=batch, pad=pad,
                buckets=buckets, log_prior=log_prior, mesh=mesh)


def tps_rpm_bij(source, target, params: Optional[Params] = None, *,
                config: Optional[Config] = None, batch: Optional[str] = None, pad: bool = False,
                buckets=None, log_prior=None, mesh=None, **overrides) -> Registration:
    """Bidirectional TPS-RPM: fits ``f: x -> y`` and ``g: y -> x`` together.

    The correspondence probability combines both directions with weights
    ``1/n`` and ``1/m`` (the reference ``lfd/registration/tps.py``
    ``tps_rpm_bij``); ``cost`` has 6 terms (``f``'s, then ``g``'s).  Options
    of this method: ``uniform_weights`` (the reference GPU path's M-step
    approximation), ``fused`` (the fused Pallas kernels: float32, at most 256
    points a cloud; interpret mode off a GPU) and ``max_points``/``refine``
    (farthest-point subsets of large clouds; see :class:`~tpsn_jax.Config`).

    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(size=(30, 3))
    >>> reg = tps_rpm_bij(x, x + 0.01, n_iter=5)
    >>> reg.correspondence.shape, reg.cost.shape
    ((30, 30), (6,))
    """
    return _run("tps-rpm-bij", source, target, params, config, overrides, batch=batch, pad=pad,
                buckets=buckets, log_prior=log_prior, mesh=mesh)


def tpsn_rpm(source, target, params: Optional[Params] = None, *, config: Optional[Config] = None,
             batch: Optional[str] = None, pad: bool = False, buckets=None, mesh=None,
             **overrides) -> Registration:
    """TPSN-RPM: joint registration of points and normals (paper Algorithm 2).

    Both clouds need normals (``tpsn_jax.Cloud.create(points, normals,
    sites=...)``).  ``warp`` is a :class:`~tpsn_jax.TPSNSpline`,
    ``correspondence`` the ``(n, m)`` point and ``normal_correspondence`` the
    ``(k, k')`` normal correspondences, ``cost`` = [point residual, beta *
    normal residual, bend term, rotation term] of the last refit, ``trace`` a
    :class:`~tpsn_jax.TPSNTrace`.  The default ``rot_coef`` is a uniform
    1e-4: the stiff z coefficient of the TPS-RPM default would resist exactly
    the tilts that normals reveal.  Normal temperatures are in units of
    ``|v - u|^2`` (unitless, at most 4 for unit normals); ``beta`` in
    length^2 (see :mod:`tpsn_jax._src.normal_anneal`).
    """
    return _run("tpsn-rpm", source, target, params, config, overrides, batch=batch, pad=pad,
                buckets=buckets, mesh=mesh)


def tps_rpm_then_tpsn(source, target, params: Optional[Params] = None, *,
                      config: Optional[Config] = None, batch: Optional[str] = None,
                      pad: bool = False, buckets=None, mesh=None, **overrides) -> Registration:
    """Baseline "TPS-RPM and TPSN": TPS-RPM's correspondences reused for one TPSN fit.

    ``beta`` (length^2) weighs the normal term of the final fit as in
    :func:`tpsn_rpm`; ``trace`` is the TPS-RPM trace and ``cost`` the TPSN
    fit's four terms.  Where a site carries several normals (the corners of a
    box), the reused correspondence of two sites is given to the pairs of
    their normals whose directions agree, ``u_k . v_l >= normal_gate``
    (``|u . v|`` with ``sign_invariant``), in the scene frame;
    ``normal_gate=-1`` reuses it for every pair (which averages orthogonal
    normals into one target).
    """
    return _run("tps-rpm-then-tpsn", source, target, params, config, overrides, batch=batch,
                pad=pad, buckets=buckets, mesh=mesh)


def tps_rpma(source, target, params: Optional[Params] = None, *, config: Optional[Config] = None,
             batch: Optional[str] = None, pad: bool = False, buckets=None, mesh=None,
             **overrides) -> Registration:
    """Baseline TPS-RPMA: TPS-RPM on clouds augmented with points ``s + eps u``.

    ``eps > 0`` (a :class:`~tpsn_jax.Params` field, default 0.01) is the
    offset of the artificial points along the normals (length units).
    ``warp`` is a :class:`~tpsn_jax.ThinPlateSpline` centred at the
    ``n + k`` augmented source points; ``correspondence`` is the ``(n, m)``
    block between original points and ``normal_correspondence`` the
    ``(k, k')`` block between artificial points.
    """
    return _run("tps-rpma", source, target, params, config, overrides, batch=batch, pad=pad,
                buckets=buckets, mesh=mesh)


for _fn, _name, _normals, _prior in (
        (tps_rpm, "tps-rpm", "", True), (tps_rpm_bij, "tps-rpm-bij", "", True),
        (tpsn_rpm, "tpsn-rpm", " and normals", False),
        (tps_rpm_then_tpsn, "tps-rpm-then-tpsn", " and normals", False),
        (tps_rpma, "tps-rpma", " and normals", False)):
    _fn.__doc__ += _ARGS.format(method=_name, normals=_normals,
                                log_prior=", log_prior" if _prior else "")
