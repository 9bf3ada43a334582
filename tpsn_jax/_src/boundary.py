"""``register``: the public boundary over :func:`solve` (validation once, size buckets, one ``jit``)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import clouds, large, normal_anneal, validate
from tpsn_jax._src.cloud import Cloud, check_fields
from tpsn_jax._src.config import KNOWN_CORRESPONDENCE, NORMAL_METHODS, Config, Params
from tpsn_jax._src.register import (Registration, _check_extent, _check_matched, _pad_cloud,
                                    denormalize)
from tpsn_jax._src.solve import BATCH_AXES, solve, solve_batch

BATCHES = (None, "sources", "targets", "pairs", "product")
_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(Config))
_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(Params))


_CALL_ARGS = ("config", "params", "batch", "pad", "buckets", "log_prior", "mesh")


def check_overrides(overrides, caller: str = "register", call_args=_CALL_ARGS) -> None:
    """``TypeError`` for a keyword that is neither an argument of ``caller`` nor a
    :class:`Config` / :class:`Params` field, naming ``caller`` and the closest name."""
    validate.unknown_names(
        overrides, list(call_args) + list(_CONFIG_FIELDS) + list(_PARAM_FIELDS), f"{caller}()",
        "; the settings are the fields of tpsn_jax.Config and tpsn_jax.Params")


def _settings(config, params, overrides, d, dtype, caller="register"):
    """``(config, params)`` with the keyword overrides applied (unknown names raise)."""
    if config is not None and not isinstance(config, Config):
        raise TypeError(f"config must be a tpsn_jax.Config or None, got {type(config).__name__}")
    if params is not None and not isinstance(params, Params):
        raise TypeError(f"params must be a tpsn_jax.Params or None, got {type(params).__name__}")
    validate.unknown_names(overrides, list(_CONFIG_FIELDS) + list(_PARAM_FIELDS), f"{caller}()",
                           "; the settings are the fields of tpsn_jax.Config and "
                           "tpsn_jax.Params")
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
    for name in ("outlier_prior", "outlier_frac"):  # used through their logarithms
        validate.positive_scalar(getattr(p, name), name, dtype, log_domain=True)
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
        validate.scalar(p.normal_gate, "normal_gate", dtype, positive=False,
                        log_domain=True)  # only compared with cosines
    elif method == "tps-rpma":
        validate.positive_scalar(p.eps, "eps", dtype)


def _host_cloud(value, name: str, normals_needed: bool) -> Cloud:
    """A validated cloud with host (numpy) arrays; plain arrays become point-only clouds."""
    weights = None
    if isinstance(value, Cloud):
        points, mask = value.points, value.mask
        sites, normals, normal_mask = value.sites, value.normals, value.normal_mask
        weights = value.weights
        label = f"{name}.points"
    else:
        points, mask, sites, normals, normal_mask = value, None, None, None, None
        label = name
    pts = validate.cloud(points, label)
    n, d = pts.shape
    mask = _host_mask(mask, n, f"{name}.mask")
    if weights is not None:
        weights = np.asarray(validate.weights(weights, n, pts.dtype, f"{name}.weights"))
        if not np.any(weights[mask] > 0):
            raise ValueError(f"{name}.weights are 0 on every point the mask keeps: at least one "
                             "point needs weight")
    if normals is None:
        if normals_needed:
            raise ValueError(f"this method needs normals on {name}: pass "
                             f"tpsn_jax.Cloud.create(points, normals) (PCA normals: "
                             "tpsn_jax.clouds.estimate_normals)")
        return Cloud(np.asarray(pts), np.asarray(mask), weights=weights)
    sites = validate.cloud(sites, f"{name}.sites", dtype=pts.dtype)
    if sites.shape[1] != d:
        raise ValueError(f"{name}.sites must be (k, {d}), got {tuple(sites.shape)}")
    normals = validate.directions(normals, sites.shape, pts.dtype, f"{name}.normals")
    normal_mask = _host_mask(normal_mask, sites.shape[0], f"{name}.normal_mask",
                             allow_all_false=True)
    return Cloud(np.asarray(pts), np.asarray(mask), np.asarray(sites), np.asarray(normals),
                 np.asarray(normal_mask), weights)


def _host_mask(value, n: int, name: str, allow_all_false: bool = False) -> np.ndarray:
    """An ``(n,)`` boolean NumPy mask (None: all True); the checks of ``validate.mask``."""
    if value is None:
        return np.ones(n, bool)
    arr = np.asarray(validate._as_array(value, name))
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {tuple(arr.shape)}")
    if not (arr.dtype == np.bool_ or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be boolean, got dtype {arr.dtype}")
    arr = arr.astype(bool)
    if not allow_all_false and n > 0 and not arr.any():
        raise ValueError(f"{name} is all False: at least one point must be kept")
    return arr


def _check_weights_method(method, items) -> None:
    """Per-point weights belong to the known-correspondence fits' objective only."""
    if method not in KNOWN_CORRESPONDENCE and any(
            getattr(c, "weights", None) is not None for c in items):
        raise ValueError(
            f"Cloud.weights are honoured by the known-correspondence methods 'tps' and 'tpsn' "
            f"only, got method={method!r}: the RPM objectives weight each point by its "
            "correspondence mass (found by the E-step), so they have no per-point weights; "
            "drop points with Cloud.mask instead")


def _pad_mask(mask, size):
    return np.pad(np.asarray(mask, bool), (0, size - len(mask)), constant_values=False)


def _padded(cloud: Cloud, n_size: int, k_size: Optional[int], dtype) -> Cloud:
    """The cloud padded to ``n_size`` points and ``k_size`` normal sites (masks False there)."""
    pts = _pad_cloud(cloud.points, n_size).astype(dtype)
    mask = _pad_mask(cloud.mask, n_size)
    weights = None if cloud.weights is None else np.pad(
        np.asarray(cloud.weights, dtype), (0, n_size - len(cloud.weights)))  # padding: weight 0
    if cloud.normals is None:
        return Cloud(pts, mask, weights=weights)
    return Cloud(pts, mask, _pad_cloud(cloud.sites, k_size).astype(dtype),
                 _pad_cloud(cloud.normals, k_size).astype(dtype),
                 _pad_mask(cloud.normal_mask, k_size), weights)


def _size(count, pad, buckets, source=False):
    """The padded size: ``buckets``, else the source's finer buckets or the target's."""
    if not pad:
        return int(count)
    if source and buckets is None:
        return clouds.source_bucket_size(int(count))
    return clouds.bucket_size(int(count), buckets)


def _stack(items: list, pad: bool, buckets, dtype, source: bool = False) -> Cloud:
    """One cloud with a leading batch axis: every item padded to one size."""
    n_size = _size(max(c.points.shape[0] for c in items), pad, buckets, source)
    k_size = None
    if items[0].normals is not None:
        k_size = _size(max(c.sites.shape[0] for c in items), pad, buckets)
    padded = [_padded(c, n_size, k_size, dtype) for c in items]
    if any(c.weights is not None for c in padded):  # a batch mixing weighted and plain clouds
        padded = [c if c.weights is not None else dataclasses.replace(
            c, weights=np.asarray(c.mask, dtype)) for c in padded]
    return jax.tree.map(lambda *a: np.stack(a), *padded)


def _as_items(value, name: str, batched: bool, normals_needed: bool) -> list:
    if not batched:
        return [_host_cloud(value, name, normals_needed)]
    if isinstance(value, Cloud):
        lead = np.shape(value.points)[:-2]
        if len(lead) != 1:
            raise ValueError(f"a batched {name} Cloud must have (b, n, d) points, got shape "
                             f"{tuple(np.shape(value.points))}")
        if (value.normals is None) != (value.sites is None) or (
                value.normals is None) != (value.normal_mask is None):
            raise ValueError(f"{name}: sites, normals and normal_mask go together (all None or "
                             "all arrays)")
        check_fields(value.points, value.mask, value.sites, value.normals, value.normal_mask,
                     prefix=f"{name}.", lead=1, weights=value.weights)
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


@functools.lru_cache(maxsize=64)
def _pair_solver(config: Config, product: bool = False):
    """``(source, target, params) -> Registration`` of one pair, or of one source against a
    batch of targets (``product``); cached, one function per setting."""
    if product:
        return lambda s, t, p: jax.vmap(lambda tt: solve(s, tt, config, p))(t)
    return lambda s, t, p: solve(s, t, config, p)


def _run_sharded(source, target, config, params, batch, mesh):
    """The batch split over ``mesh`` (``"product"``: the sources' axis)."""
    from tpsn_jax._src import sharding  # noqa: PLC0415 (device meshes only when asked for)

    axes = (0, None, None) if batch == "product" else BATCH_AXES[batch] + (None,)
    fn = _pair_solver(config, batch == "product")
    return sharding.sharded_vmap(fn, mesh, in_axes=axes)(source, target, params)


def _is_traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for tree in trees
               for leaf in jax.tree_util.tree_leaves(tree))


def _traced_cloud(value, name: str, normals_needed: bool, lead: int) -> Cloud:
    """A cloud of JAX values inside the caller's transform: shape checks only."""
    cloud = value if isinstance(value, Cloud) else Cloud.create(value)
    shape = jnp.shape(cloud.points)
    if len(shape) != 2 + lead or shape[-1] not in (2, 3):
        raise ValueError(f"{name} must be {'(b, n, d)' if lead else '(n, d)'} points with d in "
                         f"{{2, 3}}, got shape {tuple(shape)}")
    if normals_needed and cloud.normals is None:
        raise ValueError(f"this method needs normals on {name}: pass "
                         "tpsn_jax.Cloud.create(points, normals)")
    return cloud


def _register_traced(source, target, config, params, batch, log_prior, overrides, method):
    """``register`` inside the caller's ``jit``/``vmap``/``grad``: no padding, no host checks."""
    needs = method in NORMAL_METHODS
    src = _traced_cloud(source, "source", needs, int(batch in ("sources", "pairs", "product")))
    tgt = _traced_cloud(target, "target", needs, int(batch in ("targets", "pairs", "product")))
    _check_weights_method(method, (src, tgt))
    if src.points.shape[-1] != tgt.points.shape[-1]:
        raise ValueError(f"source and target must have the same dimension d, got points of "
                         f"shape {tuple(src.points.shape)} and {tuple(tgt.points.shape)}")
    if method in KNOWN_CORRESPONDENCE and src.points.shape[-2] != tgt.points.shape[-2]:
        raise ValueError(f"method={method!r} needs one target point per source point, got "
                         f"{src.points.shape[-2]} and {tgt.points.shape[-2]}")
    dtype = jnp.result_type(src.points.dtype, tgt.points.dtype)
    config, params = _settings(config, params, overrides, src.points.shape[-1], dtype)
    if config.max_points is not None:
        raise TypeError("max_points subsamples on the host: call register() outside jit/vmap/grad")
    # through the jitted core: inlined under the caller's jit, one cached program under an
    # eager grad or vmap (instead of op-by-op dispatch)
    if batch is None:
        return _run(src, tgt, config, params, log_prior, None)
    if log_prior is not None:
        raise ValueError("log_prior needs one pair (batch=None)")
    reg = _run(src, tgt, config, params, None, batch)
    lead = {"sources": src.points.shape[:1], "targets": tgt.points.shape[:1],
            "pairs": src.points.shape[:1],
            "product": src.points.shape[:1] + tgt.points.shape[:1]}[batch]
    return dataclasses.replace(reg, batch_shape=tuple(int(b) for b in lead))


def _register_subsets(src: Cloud, tgt: Cloud, config: Config, params: Params, dtype):
    """``max_points``: farthest-point subsets registered, the forward warp refined on the full clouds."""
    x_rows, y_rows = np.flatnonzero(src.mask), np.flatnonzero(tgt.mask)
    x, y = np.asarray(src.points)[x_rows], np.asarray(tgt.points)[y_rows]
    if config.normalize:  # the unit box of the full clouds, so every stage shares its units
        lo, hi = np.minimum(x.min(0), y.min(0)), np.maximum(x.max(0), y.max(0))
        centre, side = (lo + hi) / 2.0, float(np.max(hi - lo))
        side = side if side > 0 else 1.0
        x, y = (x - centre) / side, (y - centre) / side
    x, y = x.astype(dtype), y.astype(dtype)
    x_idx = large.farthest_point_indices(x, config.max_points)
    y_idx = large.farthest_point_indices(y, config.max_points)
    # the clouds are in their unit box already ("auto" always works in one: it finds the same)
    inner = config.replace(max_points=None, normalize=config.method == "auto")
    reg = _run(Cloud(x[x_idx], np.ones(len(x_idx), bool)), Cloud(y[y_idx], np.ones(len(y_idx), bool)),
               inner, params, None, None)
    f, g = reg.warp, reg.inverse
    if config.refine and (len(x_idx) < len(x) or len(y_idx) < len(y)):
        validate.dense_memory(8.0 * len(x) * len(y) * np.dtype(dtype).itemsize,
                              f"refine on the full {len(x)} x {len(y)} clouds",
                              "use refine=0 (the subsets' fit) or voxel_downsample the clouds")
        # the anneal's last temperature and bend ("auto" derives its own schedule)
        temp, bend = reg.trace.temp[-1], reg.trace.bend[-1]
        for _ in range(config.refine):
            f = _refit(f, x, y, temp=temp, bend=bend,
                       outlier_prior=params.outlier_prior, outlier_frac=params.outlier_frac,
                       sinkhorn_iters=config.sinkhorn_iters)
    if config.normalize:
        c, sd = jnp.asarray(centre, dtype), jnp.asarray(side, dtype)
        f = denormalize(f, c, sd)
        g = None if g is None else denormalize(g, c, sd)
    return dataclasses.replace(reg, warp=f, inverse=g, source_index=jnp.asarray(x_rows[x_idx]),
                               target_index=jnp.asarray(y_rows[y_idx]),
                               normalized=config.normalize)


_refit = jax.jit(large.refit_on_full_clouds, static_argnames=("sinkhorn_iters",))


def register(source, target, config: Optional[Config] = None, params: Optional[Params] = None,
             *, batch: Optional[str] = None, pad: bool = True, buckets=None, log_prior=None,
             mesh=None, **overrides) -> Registration:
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
      mesh: a 1-D device mesh (:func:`tpsn_jax.batch_mesh`): a batched call
        is split across its devices (``"product"``: along the sources), with
        results equal to the single-device ``vmap``.
      **overrides: any :class:`Config` or :class:`Params` field by name
        (``method="tps-rpm-bij"``, ``n_iter=30``, ``temp_final=1e-3``, ...);
        other names raise ``TypeError``.

    **Units.**  By default (``normalize=True``) both clouds are mapped to the
    unit box (centre and largest side of their union's bounding box),
    registered there with every length-valued hyper-parameter in unit-box
    units, and the warp is rewritten exactly on the original coordinates:
    metres, millimetres or any 2-D units give the same relative result.
    ``normalize=False`` runs the method in the caller's units (the lfd
    defaults are for metres); the expert functions (:func:`~tpsn_jax.tps_rpm`,
    ...) default to it.  Clouds all at one point raise ``ValueError``; a
    source and target whose extents differ by more than 20x, or
    ``normalize=False`` on clouds far from metre scale, warn; so does a
    result where almost no point found a correspondence.

    **Shapes.**  With ``pad=True`` the clouds (and normal sites) are padded to
    size buckets with masks (:func:`tpsn_jax.clouds.bucket_size`): a stream
    of clouds of varying size compiles once per bucket and method; the result
    equals the unpadded registration up to float rounding (``warp`` keeps the
    padded centres, with zero weights).  Batched clouds are padded to one
    size.  Under a JAX transform (traced inputs) nothing is padded or
    checked by value and :func:`~tpsn_jax.solve` runs in the caller's
    program.

    Returns:
      A :class:`~tpsn_jax.Registration` (batched: leading ``batch_shape`` axes).

    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(size=(30, 3))
    >>> reg = register(x, x + 0.01, n_iter=5)
    >>> reg.transform(np.zeros((2, 3))).shape
    (2, 3)
    """
    check_overrides(overrides)
    if batch not in BATCHES:
        raise ValueError(f"batch must be one of {BATCHES}, got {batch!r}")
    method = (config or Config()).method if "method" not in overrides else (
        Config(method=overrides["method"]).method)
    if _is_traced(source, target, params, log_prior, list(overrides.values())):
        if mesh is not None:
            raise TypeError("mesh= places arrays on devices: call register() outside jit/vmap")
        return _register_traced(source, target, config, params, batch, log_prior, overrides,
                                method)
    needs = method in NORMAL_METHODS
    srcs = _as_items(source, "source", batch in ("sources", "pairs", "product"), needs)
    tgts = _as_items(target, "target", batch in ("targets", "pairs", "product"), needs)
    if batch == "pairs" and len(srcs) != len(tgts):
        raise ValueError(f"batch='pairs' needs as many sources as targets, got {len(srcs)} and "
                         f"{len(tgts)}")
    _check_weights_method(method, srcs + tgts)
    d = srcs[0].points.shape[1]
    labels = ([f"source[{i}]" for i in range(len(srcs))] if len(srcs) > 1 else ["source"]) + (
        [f"target[{i}]" for i in range(len(tgts))] if len(tgts) > 1 else ["target"])
    for label, c in zip(labels, srcs + tgts):
        if c.points.shape[1] != d:
            raise ValueError(f"{label} is {c.points.shape[1]}-D but the source is {d}-D: source "
                             "and target must have the same dimension")
    dtype = np.result_type(*(c.points.dtype for c in srcs + tgts))
    config, params = _settings(config, params, overrides, d, dtype)
    if config.fused:
        dtype = np.dtype(np.float32)  # the kernels compute in float32
        params = jax.tree.map(lambda a: jnp.asarray(a, dtype), params)
        if log_prior is not None:
            raise ValueError("log_prior is not supported with fused=True")
        for c in srcs + tgts:
            if c.points.shape[0] > 256:
                raise ValueError(f"fused=True handles clouds of at most 256 points, got "
                                 f"{c.points.shape[0]}")
    if config.max_points is not None and (batch is not None or log_prior is not None):
        raise ValueError("max_points registers one pair (batch=None) without log_prior")
    if mesh is not None and batch is None:
        raise ValueError("mesh= splits a batch over devices: pass batch='sources', 'targets', "
                         "'pairs' or 'product'")
    if method in KNOWN_CORRESPONDENCE:
        for s, t in zip(srcs, tgts if len(tgts) == len(srcs) else tgts * len(srcs)):
            if s.points.shape[0] != t.points.shape[0]:
                raise ValueError(f"method={method!r} needs one target point per source point, "
                                 f"got {s.points.shape[0]} and {t.points.shape[0]}")
    for s in srcs:  # against the first target: a units mix-up shows on any pair
        _check_extent(method, s.points, tgts[0].points, config.normalize)
    if log_prior is not None:
        if batch is not None or method not in ("tps-rpm", "tps-rpm-bij"):
            raise ValueError("log_prior needs one pair and method 'tps-rpm' or 'tps-rpm-bij'")
        log_prior = np.asarray(validate.log_prior(log_prior, srcs[0].points.shape[0],
                                                  tgts[0].points.shape[0], dtype))
    if config.max_points is not None:
        return _register_subsets(srcs[0], tgts[0], config, params, dtype)
    if method in KNOWN_CORRESPONDENCE:
        pad = False  # one target row per source row: a single solve, nothing to bucket
    if method not in KNOWN_CORRESPONDENCE:  # dense (n, m) blocks and two bordered systems
        n_max = max(c.points.shape[0] for c in srcs)
        m_max = max(c.points.shape[0] for c in tgts)
        validate.dense_memory(
            np.dtype(dtype).itemsize * (8.0 * n_max * m_max + 4.0 * (n_max + d + 1) ** 2
                                        + 4.0 * (m_max + d + 1) ** 2),
            f"registering {n_max} onto {m_max} points",
            "use max_points= (farthest-point subsets; methods 'auto', 'tps-rpm', "
            "'tps-rpm-bij') or tpsn_jax.clouds.voxel_downsample the clouds first")
    if batch is None:
        src = _stack(srcs, pad, buckets, dtype, source=True)
        tgt = _stack(tgts, pad, buckets, dtype)
        src, tgt = jax.tree.map(lambda a: a[0], src), jax.tree.map(lambda a: a[0], tgt)
        if log_prior is not None:
            lp = np.zeros((src.points.shape[0], tgt.points.shape[0]), log_prior.dtype)
            lp[:log_prior.shape[0], :log_prior.shape[1]] = log_prior
            log_prior = lp
    else:
        src = _stack(srcs, pad, buckets, dtype, source=True)
        tgt = _stack(tgts, pad, buckets, dtype)
        if len(srcs) == 1 and batch == "targets":
            src = jax.tree.map(lambda a: a[0], src)
        if len(tgts) == 1 and batch == "sources":
            tgt = jax.tree.map(lambda a: a[0], tgt)
    if mesh is not None:
        reg = _run_sharded(src, tgt, config, params, batch, mesh)
    else:
        reg = _run(src, tgt, config, params, log_prior, batch)
    if batch is None:
        n, m = srcs[0].points.shape[0], tgts[0].points.shape[0]
        k = None if srcs[0].sites is None else srcs[0].sites.shape[0]
        l = None if tgts[0].sites is None else tgts[0].sites.shape[0]
        reg = _trim(reg, n, m, k, l, method)
        _check_matched(reg, int(srcs[0].mask.sum()), int(tgts[0].mask.sum()))
        return reg
    shape = {"sources": (len(srcs),), "targets": (len(tgts),), "pairs": (len(srcs),),
             "product": (len(srcs), len(tgts))}[batch]
    reg = dataclasses.replace(reg, batch_shape=shape)
    if batch == "sources":  # the one target's padding columns go (the sources share one size)
        reg = _trim(reg, None, tgts[0].points.shape[0], None,
                    None if tgts[0].sites is None else tgts[0].sites.shape[0], method)
    elif batch == "targets":
        reg = _trim(reg, srcs[0].points.shape[0], None,
                    None if srcs[0].sites is None else srcs[0].sites.shape[0], None, method)
    return reg


def _trim(reg: Registration, n, m, k, l, method) -> Registration:
    """A batched result with the unbatched side's padding rows (``n``, ``k``) or columns
    (``m``, ``l``) removed (None keeps that side)."""
    # sliced on the host and sent back with device_put: a new size inside a compiled bucket
    # compiles nothing (jnp.asarray of a NumPy array compiles per shape on jax >= 0.11)
    cut = lambda a, r, c: jax.device_put(np.asarray(a)[..., :r, :c])  # noqa: E731
    corr = cut(reg.correspondence, n, m)
    ncorr = reg.normal_correspondence
    if ncorr is not None:
        if method == "tpsn":  # one target normal per source normal
            k = k if k is not None else l
            l = k
        ncorr = cut(ncorr, k, l)
    mask = reg.source_mask if n is None else jax.device_put(np.asarray(reg.source_mask)[..., :n])
    return dataclasses.replace(reg, correspondence=corr, normal_correspondence=ncorr,
                               source_mask=mask)
