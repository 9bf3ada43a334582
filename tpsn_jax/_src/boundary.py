"""The public boundary over :func:`solve`: validation once, padding to size buckets, one ``jit``."""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import numpy as np

from tpsn_jax._src import clouds, normal_anneal, validate
from tpsn_jax._src.cloud import Cloud
from tpsn_jax._src.config import KNOWN_CORRESPONDENCE, NORMAL_METHODS, Config, Params
from tpsn_jax._src.register import Registration, _check_extent, _check_matched, _pad_cloud
from tpsn_jax._src.solve import solve, solve_batch

BATCHES = (None, "sources", "targets", "pairs", "product")
_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(Config))
_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(Params))


def _settings(config, params, overrides, d, dtype):
    """``(config, params)`` with the keyword overrides applied (unknown names raise)."""
    if config is not None and not isinstance(config, Config):
        raise TypeError(f"config must be a tpsn_jax.Config or None, got {type(config).__name__}")
    if params is not None and not isinstance(params, Params):
        raise TypeError(f"params must be a tpsn_jax.Params or None, got {type(params).__name__}")
    unknown = sorted(set(overrides) - set(_CONFIG_FIELDS) - set(_PARAM_FIELDS))
    if unknown:
        raise TypeError(f"register() got unknown argument(s) {unknown}; Config fields: "
                        f"{', '.join(_CONFIG_FIELDS)}; Params fields: {', '.join(_PARAM_FIELDS)}")
    config = (config or Config()).replace(
        **{k: v for k, v in overrides.items() if k in _CONFIG_FIELDS})
    base = Params.default(config.method, d, dtype) if params is None else params
    params = base.replace(**{k: v for k, v in overrides.items() if k in _PARAM_FIELDS})
    _check_params(params, config, dtype)
    return config, params


def _check_params(p: Params, config: Config, dtype) -> None:
    """Eager value checks of the hyper-parameters the method uses (skipped under a transform)."""
    if not all(validate.is_concrete(leaf) for leaf in jax.tree_util.tree_leaves(p)):
        return
    method = config.method
    validate.schedule(p.bend_init, p.bend_final, "bend", dtype,
                      decreasing=method not in KNOWN_CORRESPONDENCE)
    validate.rot_coef(p.rot_coef, p.rot_coef.shape[-1], dtype)
    if method in KNOWN_CORRESPONDENCE:
        if method == "tpsn":
            validate.scalar(p.normal_coef, "normal_coef", dtype, allow_zero=True)
        return
    validate.schedule(p.temp_init, p.temp_final, "temp", dtype)
    for name in ("outlier_prior", "outlier_frac"):
        validate.positive_scalar(getattr(p, name), name, dtype)
    if method == "auto":
        for name in ("temp_spacing", "temp_ratio", "rigid_temp_init", "rigid_temp_end"):
            validate.positive_scalar(getattr(p, name), name, dtype)
        validate.scalar(p.prior_power, "prior_power", dtype, positive=False)
    elif method == "tpsn-rpm":
        normal_anneal.validate_normal_params(p.normal_temp_init, p.normal_temp_final, p.beta_init,
                                             p.beta_final, p.normal_outlier_prior,
                                             p.normal_outlier_frac, dtype)
    elif method == "tps-rpm-then-tpsn":
        validate.positive_scalar(p.beta, "beta", dtype)
        validate.scalar(p.normal_gate, "normal_gate", dtype, positive=False)
    elif method == "tps-rpma":
        validate.positive_scalar(p.eps, "eps", dtype)


def _host_cloud(value, name: str, normals_needed: bool) -> Cloud:
    """A validated cloud with host (numpy) arrays; plain arrays become point-only clouds."""
    if isinstance(value, Cloud):
        points, mask = value.points, value.mask
        sites, normals, normal_mask = value.sites, value.normals, value.normal_mask
        label = f"{name}.points"
    else:
        points, mask, sites, normals, normal_mask = value, None, None, None, None
        label = name
    pts = validate.cloud(points, label)
    n, d = pts.shape
    mask = validate.mask(None if mask is None else np.asarray(mask), n, f"{name}.mask")
    if normals is None:
        if normals_needed:
            raise ValueError(f"this method needs normals on {name}: pass "
                             f"tpsn_jax.Cloud.create(points, normals) (PCA normals: "
                             "tpsn_jax.clouds.estimate_normals)")
        return Cloud(np.asarray(pts), np.asarray(mask))
    sites = validate.cloud(sites, f"{name}.sites", dtype=pts.dtype)
    if sites.shape[1] != d:
        raise ValueError(f"{name}.sites must be (k, {d}), got {tuple(sites.shape)}")
    normals = validate.directions(normals, sites.shape, pts.dtype, f"{name}.normals")
    normal_mask = validate.mask(None if normal_mask is None else np.asarray(normal_mask),
                                sites.shape[0], f"{name}.normal_mask", allow_all_false=True)
    return Cloud(np.asarray(pts), np.asarray(mask), np.asarray(sites), np.asarray(normals),
                 np.asarray(normal_mask))


def _pad_mask(mask, size):
    return np.pad(np.asarray(mask, bool), (0, size - len(mask)), constant_values=False)


def _padded(cloud: Cloud, n_size: int, k_size: Optional[int], dtype) -> Cloud:
    """The cloud padded to ``n_size`` points and ``k_size`` normal sites (masks False there)."""
    pts = _pad_cloud(cloud.points, n_size).astype(dtype)
    mask = _pad_mask(cloud.mask, n_size)
    if cloud.normals is None:
        return Cloud(pts, mask)
    return Cloud(pts, mask, _pad_cloud(cloud.sites, k_size).astype(dtype),
                 _pad_cloud(cloud.normals, k_size).astype(dtype),
                 _pad_mask(cloud.normal_mask, k_size))


def _size(count, pad, buckets):
    return clouds.bucket_size(int(count), buckets) if pad else int(count)


def _stack(items: list, pad: bool, buckets, dtype) -> Cloud:
    """One cloud with a leading batch axis: every item padded to one size."""
    n_size = _size(max(c.points.shape[0] for c in items), pad, buckets)
    k_size = None
    if items[0].normals is not None:
        k_size = _size(max(c.sites.shape[0] for c in items), pad, buckets)
    padded = [_padded(c, n_size, k_size, dtype) for c in items]
    return jax.tree.map(lambda *a: np.stack(a), *padded)


def _as_items(value, name: str, batched: bool, normals_needed: bool) -> list:
    if not batched:
        return [_host_cloud(value, name, normals_needed)]
    if isinstance(value, Cloud):
        lead = np.shape(value.points)[:-2]
        if len(lead) != 1:
            raise ValueError(f"a batched {name} Cloud must have (b, n, d) points, got shape "
                             f"{tuple(np.shape(value.points))}")
        value = [jax.tree.map(lambda a, i=i: np.asarray(a)[i], value) for i in range(lead[0])]
    elif hasattr(value, "ndim") and getattr(value, "ndim") == 3:
        value = list(np.asarray(value))
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"{name} must be a non-empty list of clouds (or a (b, n, d) array) "
                         f"for this batch")
    return [_host_cloud(v, f"{name}[{i}]", normals_needed) for i, v in enumerate(value)]


@functools.partial(jax.jit, static_argnames=("config", "batch"))
def _run(source, target, config, params, log_prior, batch):
    if batch is None:
        return solve(source, target, config, params, log_prior)
    return solve_batch(source, target, config, params, batch)


def register(source, target, config: Optional[Config] = None, params: Optional[Params] = None,
             *, batch: Optional[str] = None, pad: bool = True, buckets=None, log_prior=None,
             **overrides) -> Registration:
    r"""Registers ``source`` onto ``target``: validation, padding to size buckets, one ``jit``.

    Args:
      source: the source (demonstration): an ``(n, d)`` array (any units,
        ``d`` in {2, 3}) or a :class:`~tpsn_jax.Cloud` (normal methods need
        its normals); a list of them (or ``(b, n, d)``) when ``batch`` says
        the sources are batched.
      target: the target (test) cloud in the same units, likewise.
      config: a :class:`~tpsn_jax.Config` (default ``Config()``: ``"auto"``).
      params: a :class:`~tpsn_jax.Params` (default the method's
        :meth:`~tpsn_jax.Params.default`).
      batch: None (one pair), ``"sources"`` (many sources onto one target),
        ``"targets"`` (one source onto many targets), ``"pairs"`` (source
        ``i`` onto target ``i``) or ``"product"`` (every source onto every
        target; leading axes ``(b_sources, b_targets)``).
      pad: pad the clouds to size buckets (:func:`tpsn_jax.clouds.bucket_size`
        or ``buckets``) so a stream of clouds of varying size compiles once
        per bucket; padded points carry no mass.
      buckets: explicit bucket sizes.
      log_prior: optional ``(n, m)`` log prior on the correspondences
        (``"tps-rpm"``, ``"tps-rpm-bij"``; one pair only).
      **overrides: any :class:`Config` or :class:`Params` field by name
        (``method="tps-rpm-bij"``, ``n_iter=30``, ``temp_final=1e-3``, ...);
        other names raise ``TypeError``.

    Returns:
      A :class:`~tpsn_jax.Registration` (batched: leading ``batch_shape`` axes).

    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(size=(30, 3))
    >>> reg = register(x, x + 0.01, n_iter=5)
    >>> reg.transform(np.zeros((2, 3))).shape
    (2, 3)
    """
    if batch not in BATCHES:
        raise ValueError(f"batch must be one of {BATCHES}, got {batch!r}")
    method = (config or Config()).method if "method" not in overrides else (
        Config(method=overrides["method"]).method)
    needs = method in NORMAL_METHODS
    srcs = _as_items(source, "source", batch in ("sources", "pairs", "product"), needs)
    tgts = _as_items(target, "target", batch in ("targets", "pairs", "product"), needs)
    if batch == "pairs" and len(srcs) != len(tgts):
        raise ValueError(f"batch='pairs' needs as many sources as targets, got {len(srcs)} and "
                         f"{len(tgts)}")
    d = srcs[0].points.shape[1]
    for i, c in enumerate(srcs + tgts):
        if c.points.shape[1] != d:
            raise ValueError(f"every cloud must be {d}-D like the first source; cloud {i} is "
                             f"{c.points.shape[1]}-D")
    dtype = np.result_type(*(c.points.dtype for c in srcs + tgts))
    config, params = _settings(config, params, overrides, d, dtype)
    if method in KNOWN_CORRESPONDENCE:
        for s, t in zip(srcs, tgts if len(tgts) == len(srcs) else tgts * len(srcs)):
            if s.points.shape[0] != t.points.shape[0]:
                raise ValueError(f"method={method!r} needs one target point per source point, "
                                 f"got {s.points.shape[0]} and {t.points.shape[0]}")
    for s in srcs:  # against the first target: a units mix-up shows on any pair
        _check_extent(method, s.points, tgts[0].points, config.unit_box)
    if log_prior is not None:
        if batch is not None or method not in ("tps-rpm", "tps-rpm-bij"):
            raise ValueError("log_prior needs one pair and method 'tps-rpm' or 'tps-rpm-bij'")
        log_prior = np.asarray(validate.log_prior(log_prior, srcs[0].points.shape[0],
                                                  tgts[0].points.shape[0], dtype))
    if batch is None:
        src = _stack(srcs, pad, buckets, dtype)
        tgt = _stack(tgts, pad, buckets, dtype)
        src, tgt = jax.tree.map(lambda a: a[0], src), jax.tree.map(lambda a: a[0], tgt)
        if log_prior is not None:
            lp = np.zeros((src.points.shape[0], tgt.points.shape[0]), log_prior.dtype)
            lp[:log_prior.shape[0], :log_prior.shape[1]] = log_prior
            log_prior = lp
    else:
        src = _stack(srcs, pad, buckets, dtype)
        tgt = _stack(tgts, pad, buckets, dtype)
        if len(srcs) == 1 and batch == "targets":
            src = jax.tree.map(lambda a: a[0], src)
        if len(tgts) == 1 and batch == "sources":
            tgt = jax.tree.map(lambda a: a[0], tgt)
    reg = _run(src, tgt, config, params, log_prior, batch)
    if batch is None:
        n, m = srcs[0].points.shape[0], tgts[0].points.shape[0]
        k = None if srcs[0].sites is None else srcs[0].sites.shape[0]
        l = None if tgts[0].sites is None else tgts[0].sites.shape[0]
        ncorr = reg.normal_correspondence
        if ncorr is not None:
            ncorr = ncorr[:k, :(k if method == "tpsn" else l)]
        reg = dataclasses.replace(reg, correspondence=reg.correspondence[:n, :m],
                                  normal_correspondence=ncorr, source_mask=reg.source_mask[:n])
        _check_matched(reg, n, m)
        return reg
    shape = {"sources": (len(srcs),), "targets": (len(tgts),), "pairs": (len(srcs),),
             "product": (len(srcs), len(tgts))}[batch]
    return dataclasses.replace(reg, batch_shape=shape)
