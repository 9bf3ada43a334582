r"""``register(source, target)``: one call for every registration method, a result that warps anything.

:func:`register` dispatches to the functional API (:func:`~tpsn_jax.fit_tps`,
:func:`~tpsn_jax.tps_rpm`, :func:`~tpsn_jax.tps_rpm_bij`,
:func:`~tpsn_jax.fit_tpsn`, :func:`~tpsn_jax.tpsn_rpm`,
:func:`~tpsn_jax.tps_rpm_then_tpsn`, :func:`~tpsn_jax.tps_rpma`) with the
same defaults (metre-scale tabletop scenes) and returns a
:class:`Registration`: a pytree whose ``transform`` applies the warp to *any*
points (not only the source), with Jacobians, normals, poses and vectors, and
which saves to / loads from ``.npz``.

With ``normalize=True`` both clouds are mapped to the unit box
``p' = (p - c) / s`` (``c`` the centre of the union's bounding box, ``s`` its
largest side), registered there, and the result is the warp
``p -> s f((p - c) / s) + c`` in the original units, rewritten exactly as a
spline of the same type on the original coordinates (the kernels are
homogeneous: ``-r`` and ``r^3`` scale by a power of ``s``, ``r^2 log r`` up to
a term the side conditions turn into a constant).  Hyper-parameters are then
in unit-box units; use it for clouds far from metre scale (millimetre CAD
meshes, say).  Normals are unchanged by the (uniform) scaling.

:func:`register_batch` registers many sources against one target in one
``vmap``: sources of different sizes are padded to one bucket with masks
(:func:`tpsn_jax.clouds.pad_clouds`), so the batch equals the loop.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import warnings
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import anneal, clouds, normal_anneal, normals, tps, trajectory, validate
from tpsn_jax._src.linalg import einsum, mm

METHODS = ("auto", "tps", "tps-rpm", "tps-rpm-bij", "tpsn", "tpsn-rpm", "tps-rpm-then-tpsn",
           "tps-rpma")
NORMAL_METHODS = ("tpsn", "tpsn-rpm", "tps-rpm-then-tpsn", "tps-rpma")
KNOWN_CORRESPONDENCE = ("tps", "tpsn")

_FUNCTIONS = {
    "auto": anneal.tps_rpm_auto, "tps": tps.fit_tps, "tps-rpm": anneal.tps_rpm, "tps-rpm-bij": anneal.tps_rpm_bij,
    "tpsn": normals.fit_tpsn, "tpsn-rpm": normal_anneal.tpsn_rpm,
    "tps-rpm-then-tpsn": normal_anneal.tps_rpm_then_tpsn, "tps-rpma": normal_anneal.tps_rpma,
}
# arguments register supplies itself (positional data of the functional API)
_SUPPLIED = {"x", "y", "x_sites", "x_normals", "y_sites", "y_normals", "sites", "normals",
             "target_normals", "normalize"}
_DEFAULTS = {"tps": dict(bend_coef=1e-4), "tpsn": dict(bend_coef=1e-4),
             "tps-rpma": dict(eps=0.01)}


def _static(**kw):
    return dataclasses.field(metadata=dict(static=True), **kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Registration:
    """The result of :func:`register` (a pytree; ``method`` and ``batch_shape`` are static).

    Attributes:
      warp: the source -> target warp: a :class:`~tpsn_jax.ThinPlateSpline`
        or a :class:`~tpsn_jax.TPSNSpline` (any warp of
        :mod:`tpsn_jax._src.trajectory`, e.g. a :class:`~tpsn_jax.Composition`,
        also works and saves).
      inverse: the target -> source warp of ``tps-rpm-bij``, else None.
      correspondence: ``(n, m)`` soft correspondence (``tps``/``tpsn``: the
        identity of the given pairs); zero rows on padded source points.
      normal_correspondence: ``(k, k')`` normal correspondence of the normal
        methods (``tpsn``: identity), else None.
      cost: objective terms of the final fit (see each method; ``tps``:
        ``[data, bend, rot]``, ``tpsn``: ``[data, normal, bend, rot]``), in
        unit-box units when registered with ``normalize=True``.
      trace: annealing trace (:class:`~tpsn_jax.RPMTrace` /
        :class:`~tpsn_jax.TPSNTrace`), None for known correspondences.
      source_mask: ``(n,)`` bool, False on padded source rows.
      method: the method name.
      batch_shape: ``()``, or the leading batch axes of every array (a
        batched registration: ``(b,)``, or ``(b_sources, b_targets)`` for
        every source against every target).
      normalized: registered in the unit box (``normalize=True``).
    """

    warp: Any
    inverse: Any
    correspondence: jax.Array
    normal_correspondence: Optional[jax.Array]
    cost: jax.Array
    trace: Any
    source_mask: jax.Array
    method: str = _static(default="tps-rpm-bij")
    batch_shape: tuple = _static(default=())
    normalized: bool = _static(default=False)

    # ---- applying the warp -------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return int(_first_array(self.warp).shape[-1])

    @property
    def total_cost(self) -> jax.Array:
        """Sum of :attr:`cost` (lower is better; ``(b,)`` when batched)."""
        return jnp.sum(self.cost, axis=-1)

    def _points(self, points, name="points"):
        arr = validate.array(points, name)
        if arr.ndim < 1 or arr.shape[-1] != self.dim:
            raise ValueError(f"{name} must be (..., {self.dim}), got shape {tuple(arr.shape)}")
        return arr

    def _map(self, fn, *args):
        apply = lambda w: fn(w, *args)  # noqa: E731
        for _ in self.batch_shape:
            apply = jax.vmap(apply)
        return apply(self.warp)

    def transform(self, points) -> jax.Array:
        """Warps any points: ``(..., d) -> (..., d)`` (``(b, ..., d)`` when batched)."""
        return self._map(trajectory.warp_points, self._points(points))

    __call__ = transform

    def jacobian(self, points) -> jax.Array:
        """``(..., d, d)`` Jacobians ``J[g, a] = d f_g / d x_a`` at ``(..., d)`` points."""
        return self._map(trajectory.warp_jacobian, self._points(points))

    def transform_vectors(self, points, vectors) -> jax.Array:
        """Tangent vectors (forces, velocities) at ``points`` (before warping): ``J_f(p) u``."""
        return self._map(trajectory.warp_vectors, self._points(points), vectors)

    def transform_normals(self, points, normals, *, normalize: bool = True) -> jax.Array:
        """Normals at ``points`` mapped as in the paper (eq. 9): ``J_f(p) u``, unit length
        if ``normalize`` (``(..., d)``)."""
        out = self.transform_vectors(points, normals)
        if normalize:
            norm = jnp.linalg.norm(out, axis=-1, keepdims=True)
            out = out / jnp.maximum(norm, jnp.finfo(out.dtype).tiny)
        return out

    def transform_poses(self, poses, *, orthogonalize: Optional[str] = "cross") -> jax.Array:
        """``(..., d+1, d+1)`` homogeneous poses: positions by ``f``, rotations by ``J_f R``
        orthonormalised (see :func:`~tpsn_jax.warp_poses`)."""
        return self._map(lambda w, p: trajectory.warp_poses(w, p, orthogonalize=orthogonalize),
                         poses)

    def __getitem__(self, index) -> "Registration":
        """The ``index``-th registration along the first batch axis."""
        if not self.batch_shape:
            raise TypeError("only a batched Registration can be indexed")
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index must be an int, got {type(index).__name__}")
        size = self.batch_shape[0]
        if not -size <= int(index) < size:
            raise IndexError(f"index {int(index)} is out of range for a batch of {size}")
        item = jax.tree.map(lambda a: a[index], self)
        return dataclasses.replace(item, batch_shape=self.batch_shape[1:])

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("len() of an unbatched Registration")
        return self.batch_shape[0]

    def __repr__(self) -> str:
        shape = self.correspondence.shape
        kind = type(_core_warp(self.warp)).__name__
        normalised = self.normalized
        try:
            cost = np.asarray(self.total_cost)
            cost_s = (f"{float(cost):.4g}" if cost.ndim == 0 else
                      "[" + ", ".join(f"{c:.3g}" for c in cost[:4]) + (", ...]" if len(cost) > 4 else "]"))
        except Exception:  # a tracer inside the user's transform
            cost_s = "<traced>"
        batch = f"batch_shape={self.batch_shape}, " if self.batch_shape else ""
        return (f"Registration(method={self.method!r}, {batch}d={self.dim}, "
                f"n={shape[-2]} source -> m={shape[-1]} target points, warp={kind}"
                f"{' (unit-box normalised)' if normalised else ''}, "
                f"inverse={'yes' if self.inverse is not None else 'no'}, total_cost={cost_s})")

    # ---- saving ---------------------------------------------------------------------------
    def save(self, path) -> None:
        """Writes every array and the warp's structure to an ``.npz`` (no pickle).

        ``path`` gets the suffix ``.npz`` if it has none; it must not be a folder.  The
        file is written atomically (a temporary file in the same folder, then renamed),
        so a failed save leaves no partial file.
        """
        out = {"format": np.array(_FORMAT), "method": np.array(self.method),
               "batch_shape": np.array(self.batch_shape, np.int64),
               "normalized": np.array(bool(self.normalized))}
        for name in ("warp", "inverse", "correspondence", "normal_correspondence", "cost", "trace",
                     "source_mask"):
            _encode(getattr(self, name), name, out)
        if hasattr(path, "write") and not isinstance(path, (str, os.PathLike)):
            np.savez(path, **out)  # an open binary file: the caller owns atomicity
            return
        path = os.fspath(path)
        if os.path.isdir(path):
            raise IsADirectoryError(f"path {path!r} is a folder; give a file name such as "
                                    f"{os.path.join(path, 'warp.npz')!r}")
        if not path.endswith(".npz"):
            path += ".npz"
        clouds.atomic_write(path, lambda fh: np.savez(fh, **out))

    @classmethod
    def load(cls, path) -> "Registration":
        """Reads a :meth:`save` file (every spline type, compositions and traces).

        Raises:
          FileNotFoundError: no such file.
          ValueError: the file is not a complete, consistent saved Registration (empty,
            truncated, a missing key, an unknown type tag, arrays of the wrong shape or
            batch size, NaN/inf coefficients); the message names the file.
        """
        if not (hasattr(path, "read") and not isinstance(path, (str, os.PathLike))):
            path = os.fspath(path)  # else an open binary file
            if not os.path.exists(path):
                raise FileNotFoundError(f"no such file: {path}")
            if os.path.isdir(path):
                raise ValueError(f"{path} is a folder, not a saved tpsn_jax Registration (.npz)")
        try:
            with np.load(path, allow_pickle=False) as data:
                flat = {k: data[k] for k in data.keys()}
        except Exception as err:  # noqa: BLE001 - EOFError, BadZipFile, ValueError, OSError...
            raise ValueError(f"{path} is not a saved tpsn_jax Registration (.npz): "
                             f"{type(err).__name__}: {err}") from err
        if not isinstance(flat, dict) or flat.get("format") is None or str(flat["format"]) != _FORMAT:
            raise ValueError(f"{path} is not a saved tpsn_jax Registration")
        try:
            batch = tuple(int(b) for b in np.atleast_1d(flat["batch_shape"]))
            if np.ndim(flat["batch_shape"]) != 1 or any(b < 1 for b in batch):
                raise ValueError(f"batch_shape {flat['batch_shape'].tolist()} is not a shape")
            method = str(flat["method"])
            fields = {name: _decode(flat, name) for name in (
                "warp", "inverse", "correspondence", "normal_correspondence", "cost", "trace",
                "source_mask")}
            normalized = bool(flat.get("normalized", False))
        except KeyError as err:
            raise ValueError(f"{path}: missing entry {err} (a truncated or edited file)") from None
        except (ValueError, TypeError) as err:
            raise ValueError(f"{path}: {err}") from None
        reg = cls(**fields, method=method, batch_shape=batch,
                  normalized=normalized)
        _check_loaded(reg, path)
        return reg


def _check_loaded(reg, path) -> None:
    """Shapes, batch size, method and finiteness of a loaded Registration."""
    if reg.method not in METHODS:
        raise ValueError(f"{path}: unknown method {reg.method!r}")
    core = _core_warp(reg.warp)
    if not hasattr(core, "ctrl_nd"):
        raise ValueError(f"{path}: the warp is a {type(core).__name__}, not a spline")
    lead = tuple(reg.batch_shape)
    nb = len(lead)
    leaves = jax.tree_util.tree_leaves(reg)
    for leaf in leaves:
        arr = np.asarray(leaf)
        if arr.ndim < nb or arr.shape[:nb] != lead:
            raise ValueError(f"{path}: an array of shape {arr.shape} does not have the batch "
                             f"shape {reg.batch_shape}")
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            raise ValueError(f"{path}: the saved arrays contain NaN or inf")
    ctrl = np.asarray(core.ctrl_nd)
    if ctrl.ndim != nb + 2 or ctrl.shape[-1] not in (2, 3):
        raise ValueError(f"{path}: spline centres have shape {ctrl.shape}, expected "
                         f"{lead + ('n', 'd')}")
    d = ctrl.shape[-1]
    for warp_name in ("warp", "inverse"):
        w = getattr(reg, warp_name)
        if w is None:
            continue
        try:
            validate.warp(jax.tree.map(lambda a: a[(0,) * nb], w) if nb else w, d,
                          jnp.asarray(ctrl).dtype, f"{path}: {warp_name}")
        except (TypeError, ValueError) as err:
            raise ValueError(str(err)) from None
        for field, arr in _spline_fields(w):
            if arr.ndim == nb + 2 and arr.shape[-1] != d:
                raise ValueError(f"{path}: {warp_name}.{field} has shape {arr.shape}, the warp "
                                 f"is {d}-D")
        c = _core_warp(w)
        if hasattr(c, "w_nd") and np.shape(c.w_nd) != np.shape(c.ctrl_nd):
            raise ValueError(f"{path}: {warp_name}.w_nd has shape {np.shape(c.w_nd)}, expected "
                             f"{np.shape(c.ctrl_nd)} like its centres")
    corr = np.asarray(reg.correspondence)
    mask = np.asarray(reg.source_mask)
    if corr.ndim != nb + 2 or mask.shape != corr.shape[:nb + 1]:
        raise ValueError(f"{path}: correspondence {corr.shape} and source_mask {mask.shape} "
                         f"do not match")


def _spline_fields(warp):
    core = _core_warp(warp)
    if dataclasses.is_dataclass(core):
        return [(f.name, np.asarray(getattr(core, f.name))) for f in dataclasses.fields(core)
                if hasattr(getattr(core, f.name), "shape")]
    return []


_FORMAT = "tpsn_jax.Registration/1"
_TYPES = {"ThinPlateSpline": tps.ThinPlateSpline, "TPSNSpline": normals.TPSNSpline,
          "AffineMap": trajectory.AffineMap, "RPMTrace": anneal.RPMTrace,
          "TPSNTrace": normal_anneal.TPSNTrace}


def _encode(obj, key, out):
    if obj is None:
        out[key + ".type"] = np.array("None")
    elif isinstance(obj, trajectory.Composition):
        out[key + ".type"] = np.array("Composition")
        out[key + ".n"] = np.array(len(obj.warps))
        for i, part in enumerate(obj.warps):
            _encode(part, f"{key}.{i}", out)
    elif type(obj).__name__ in _TYPES and isinstance(obj, _TYPES[type(obj).__name__]):
        out[key + ".type"] = np.array(type(obj).__name__)
        names = obj._fields if isinstance(obj, tuple) else [f.name for f in dataclasses.fields(obj)]
        for name in names:
            _encode(getattr(obj, name), f"{key}.{name}", out)
    elif isinstance(obj, (jax.Array, np.ndarray, np.generic, float, int, bool)):
        out[key + ".type"] = np.array("array")
        out[key] = np.asarray(obj)
    else:
        raise TypeError(f"cannot save a {type(obj).__name__} in a Registration")


def _decode(flat, key):
    kind = str(flat[key + ".type"])
    if kind not in ("None", "array", "Composition") and kind not in _TYPES:
        raise ValueError(f"unknown type tag {kind!r} for {key!r}")
    if kind == "None":
        return None
    if kind == "array":
        return jnp.asarray(flat[key])
    if kind == "Composition":
        return trajectory.Composition(tuple(_decode(flat, f"{key}.{i}")
                                            for i in range(int(flat[key + ".n"]))))
    cls = _TYPES[kind]
    names = cls._fields if issubclass(cls, tuple) else [f.name for f in dataclasses.fields(cls)]
    return cls(*[_decode(flat, f"{key}.{name}") for name in names])


def _core_warp(warp):
    if isinstance(warp, trajectory.Composition):
        return next(w for w in warp.warps if not isinstance(w, trajectory.AffineMap))
    return warp


def _first_array(warp):
    core = _core_warp(warp)
    return core.ctrl_nd


# ---- normalisation ---------------------------------------------------------------------------
unit_box = anneal.unit_box


def denormalize(f, centre, side):
    """The spline ``p -> s f((p - c) / s) + c`` of the same type on the original coordinates."""
    if isinstance(f, tps.ThinPlateSpline):
        return anneal.denormalize_spline(f, centre, side)
    # TPSN: r^3 is homogeneous of degree 3 and psi_k of degree 2, exactly
    lin = f.aff_Dd[1:]
    trans = side * f.aff_Dd[0] - mm(centre, lin) + centre
    return normals.TPSNSpline(f.ctrl_nd * side + centre[None, :], f.sites_kd * side + centre[None, :],
                              f.dirs_kd, f.w_nd / (side * side), f.v_kd / side,
                              jnp.concatenate([trans[None, :], lin], axis=0))


# ---- cost terms of the known-correspondence fits ----------------------------------------------
def _tps_cost(f, x_nd, y_nd, wt_n, bend, rot_d):
    res = f(x_nd) - y_nd
    lin_dev = f.aff_Dd[1:] - jnp.eye(x_nd.shape[1], dtype=x_nd.dtype)
    return jnp.stack([jnp.sum(wt_n[:, None] * res * res), bend * f.bending_energy(),
                      jnp.sum(rot_d[:, None] * lin_dev * lin_dev)])


def _tpsn_cost(f, x_nd, y_nd, wt_n, s_kd, u_kd, v_kd, nwt_k, bend, rot_d):
    base = _tps_cost(f, x_nd, y_nd, wt_n, bend, rot_d)
    res_k = einsum("kga,ka->kg", f.jacobian(s_kd), u_kd) - v_kd
    return jnp.stack([base[0], jnp.sum(nwt_k[:, None] * res_k * res_k), base[1], base[2]])


# ---- argument handling ----------------------------------------------------------------------
def _check_method(method):
    if not isinstance(method, str) or method.replace("_", "-").lower() not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return method.replace("_", "-").lower()


def _check_options(method, options):
    params = inspect.signature(_FUNCTIONS[method]).parameters
    allowed = sorted(k for k, p in params.items() if k not in _SUPPLIED and
                     p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))
    for key in options:
        if key not in allowed:
            raise TypeError(f"register(method={method!r}) got an unknown option {key!r}; "
                            f"options of this method: {', '.join(allowed)}")
    return dict(_DEFAULTS.get(method, {}), **options)


def auto_normal_radius(points) -> float:
    """4 times the median nearest-neighbour spacing of a cloud (a PCA radius that sees a patch)."""
    pts = np.asarray(points, float)
    best = np.full(len(pts), np.inf)
    sq = np.sum(pts * pts, axis=1)
    for start in range(0, len(pts), 1024):
        blk = slice(start, start + 1024)
        d2 = sq[blk, None] + sq[None, :] - 2.0 * pts[blk] @ pts.T
        d2[np.arange(d2.shape[0]), np.arange(start, start + d2.shape[0])] = np.inf
        best[blk] = np.min(d2, axis=1)
    spacing = float(np.sqrt(np.maximum(np.median(best), 0.0)))
    return 4.0 * spacing if spacing > 0 else 1.0


def _normals_for(points, normals, sites, side, radius):
    """``(sites, normals, ambiguous_any)`` of one side; ``normals="auto"`` estimates PCA normals."""
    if isinstance(normals, str):
        if normals != "auto":
            raise ValueError(f"{side}_normals must be an array, 'auto' or None, got {normals!r}")
        if not validate.is_concrete(points):
            raise TypeError(f"{side}_normals='auto' needs concrete points (estimate the normals "
                            "outside jit with tpsn_jax.clouds.estimate_normals)")
        pts = np.asarray(points, float)
        rad = auto_normal_radius(pts) if radius is None else radius
        est = clouds.estimate_normals(pts, rad)
        return jnp.asarray(pts, points.dtype), jnp.asarray(est.normals, points.dtype), bool(
            np.any(est.ambiguous))
    if normals is None:
        raise ValueError(f"this method needs {side}_normals ((k, d) array or 'auto')")
    if sites is None:
        arr = validate.array(normals, f"{side}_normals", dtype=points.dtype)
        if tuple(arr.shape) != tuple(points.shape):
            raise ValueError(f"{side}_normals must be {tuple(points.shape)} (one per {side} point) "
                             f"when {side}_sites is not given, got {tuple(arr.shape)}")
        return points, arr, False
    s = validate.cloud(sites, f"{side}_sites", dtype=points.dtype)
    if s.shape[1] != points.shape[1]:
        raise ValueError(f"{side}_sites must be (k, {points.shape[1]}), got {tuple(s.shape)}")
    return s, validate.directions(normals, s.shape, points.dtype, f"{side}_normals"), False


def _call(method, x_nd, y_md, xs, xu, ys, yv, opts, normalize):
    """Runs the functional API (traceable); returns a Registration."""
    fn = _FUNCTIONS[method]
    d = x_nd.shape[1]
    if method == "tps":
        x_mask = opts.get("mask")
        y_mask = x_mask
    else:
        x_mask, y_mask = opts.get("x_mask"), opts.get("y_mask")
    x_mask_n = jnp.ones(x_nd.shape[0], bool) if x_mask is None else jnp.asarray(x_mask, bool)
    y_mask_m = jnp.ones(y_md.shape[0], bool) if y_mask is None else jnp.asarray(y_mask, bool)
    normalized = bool(normalize) or method == "auto"
    normalize = bool(normalize) and method != "auto"  # auto works in the unit box itself
    if normalize:
        centre, side = unit_box(x_nd, y_md, x_mask_n, y_mask_m)
        unit = lambda p: (p - centre[None, :]) / side
        x_nd, y_md = unit(x_nd), unit(y_md)
        if xs is not None:
            xs, ys = unit(xs), unit(ys)
    if method == "tps":
        f = fn(x_nd, y_md, **opts)
        wt = opts.get("weights")
        wt_n = jnp.ones(x_nd.shape[0], x_nd.dtype) if wt is None else jnp.asarray(wt, x_nd.dtype)
        wt_n = jnp.where(x_mask_n, wt_n, jnp.zeros_like(wt_n))
        rot_d = jnp.broadcast_to(jnp.asarray(opts.get("rot_coef", 0.0), x_nd.dtype), (d,))
        cost = _tps_cost(f, x_nd, y_md, wt_n, jnp.asarray(opts["bend_coef"], x_nd.dtype), rot_d)
        corr = jnp.where(x_mask_n[:, None], jnp.eye(x_nd.shape[0], dtype=x_nd.dtype), 0.0)
        res = anneal.RegistrationResult(f, None, corr, cost, None, None)
    elif method == "tpsn":
        f = fn(x_nd, y_md, xs, xu, yv, **opts)
        k = xs.shape[0]
        wt = opts.get("weights")
        wt_n = jnp.ones(x_nd.shape[0], x_nd.dtype) if wt is None else jnp.asarray(wt, x_nd.dtype)
        wt_n = jnp.where(x_mask_n, wt_n, jnp.zeros_like(wt_n))
        nwt = opts.get("normal_weights")
        nwt_k = jnp.ones(k, x_nd.dtype) if nwt is None else jnp.asarray(nwt, x_nd.dtype)
        nmask = opts.get("normal_mask")
        if nmask is not None:
            nwt_k = jnp.where(jnp.asarray(nmask, bool), nwt_k, jnp.zeros_like(nwt_k))
        nwt_k = jnp.asarray(opts.get("normal_coef", 1.0), x_nd.dtype) * nwt_k
        rot_d = jnp.broadcast_to(jnp.asarray(opts.get("rot_coef", 0.0), x_nd.dtype), (d,))
        cost = _tpsn_cost(f, x_nd, y_md, wt_n, xs, xu, yv, nwt_k,
                          jnp.asarray(opts["bend_coef"], x_nd.dtype), rot_d)
        corr = jnp.where(x_mask_n[:, None], jnp.eye(x_nd.shape[0], dtype=x_nd.dtype), 0.0)
        res = anneal.RegistrationResult(f, None, corr, cost, None, jnp.eye(k, dtype=x_nd.dtype))
    elif method in ("auto", "tps-rpm", "tps-rpm-bij"):
        res = fn(x_nd, y_md, **opts)
    else:
        res = fn(x_nd, y_md, xs, xu, ys, yv, **opts)
    f, g = res.f, res.g
    if normalize:
        f = denormalize(f, centre, side)
        g = None if g is None else denormalize(g, centre, side)
    return Registration(warp=f, inverse=g, correspondence=res.corr,
                        normal_correspondence=res.normal_corr, cost=res.cost, trace=res.trace,
                        source_mask=x_mask_n, method=method, normalized=normalized)


def _prepare(method, source, target, source_normals, target_normals, source_sites, target_sites,
             normal_radius, options):
    method = _check_method(method)
    opts = _check_options(method, options)
    same = method in KNOWN_CORRESPONDENCE
    x_nd, y_md = validate.cloud_pair(source, "source", target, "target", same_length=same)
    xs = xu = ys = yv = None
    if method in NORMAL_METHODS:
        xs, xu, amb_x = _normals_for(x_nd, source_normals, source_sites, "source", normal_radius)
        if method == "tpsn":
            if target_normals is None or isinstance(target_normals, str):
                raise ValueError("method='tpsn' needs target_normals: one (k, d) array matching "
                                 "source_normals (known normal correspondences)")
            yv = validate.directions(target_normals, xs.shape, x_nd.dtype, "target_normals",
                                     nonzero=False)
            ys, amb_y = xs, False
        else:
            ys, yv, amb_y = _normals_for(y_md, target_normals, target_sites, "target",
                                         normal_radius)
        if (amb_x or amb_y) and method in ("tpsn-rpm", "tps-rpm-then-tpsn"):
            opts.setdefault("sign_invariant", True)
    elif source_normals is not None or target_normals is not None:
        raise ValueError(f"method={method!r} uses no normals; pick one of {NORMAL_METHODS} or "
                         "drop source_normals/target_normals")
    return method, x_nd, y_md, xs, xu, ys, yv, opts


# options that select a program (static under jit); every other option is data
_STATIC_OPTIONS = {"n_iter", "em_iter", "sinkhorn_iters", "sign_invariant", "normal_scale",
                   "bidirectional", "init"}
# per-point options and the cloud whose rows they follow: padded with False / 0 like the cloud
_PER_POINT = {"mask": ("x",), "x_mask": ("x",), "y_mask": ("y",), "weights": ("x",),
              "x_normal_mask": ("xs",), "y_normal_mask": ("ys",), "normal_mask": ("xs",),
              "normal_weights": ("xs",), "log_prior": ("x", "y")}
_MASK_KEYS = {"x": {"tps": "mask", "tpsn": "mask"}, "y": {}, "xs": {"tpsn": "normal_mask"},
              "ys": {}}


def _mask_key(method, side):
    if method in KNOWN_CORRESPONDENCE:
        return _MASK_KEYS[side].get(method)
    return {"x": "x_mask", "y": "y_mask", "xs": "x_normal_mask", "ys": "y_normal_mask"}[side]


def _pad_cloud(arr, size):
    """Rows padded by repeating the first row (finite, masked out)."""
    arr = np.asarray(arr)
    out = np.empty((size,) + arr.shape[1:], arr.dtype)
    out[:len(arr)] = arr
    out[len(arr):] = arr[0]
    return out


def _jit_call(method, x_nd, y_md, xs, xu, ys, yv, dyn, static, normalize):
    return _call(method, x_nd, y_md, xs, xu, ys, yv, dict(dyn, **dict(static)), normalize)


_jitted_call = jax.jit(_jit_call, static_argnames=("method", "static", "normalize"))


def _split_options(opts):
    static, dyn = {}, {}
    for key, value in opts.items():
        if key in _STATIC_OPTIONS or value is None or isinstance(value, (bool, str)):
            static[key] = value
        else:
            dyn[key] = value
    return tuple(sorted(static.items())), dyn


def _sizes(method, n, m, k, l, buckets):
    size = lambda c: None if c is None else clouds.bucket_size(int(c), buckets)
    if method in KNOWN_CORRESPONDENCE:  # one target row per source row (and normal)
        return size(n), size(n), size(k), size(k)
    if buckets is None:  # the source's cost is cubic in its size: finer buckets
        src = lambda c: None if c is None else clouds.source_bucket_size(int(c))
        return src(n), size(m), src(k), size(l)
    return size(n), size(m), size(k), size(l)


def _pad_problem(method, x_nd, y_md, xs, xu, ys, yv, opts, buckets):
    """Pads the clouds (and per-point options) to bucket sizes with masks (host-side NumPy)."""
    n, m = x_nd.shape[0], y_md.shape[0]
    k = None if xs is None else xs.shape[0]
    l = None if ys is None else ys.shape[0]
    N, M, K, L = _sizes(method, n, m, k, l, buckets)
    counts = {"x": (n, N), "y": (m, M), "xs": (k, K), "ys": (l, L)}
    dt = np.dtype(x_nd.dtype)
    opts = dict(opts)
    for side in ("x", "y", "xs", "ys"):  # the masks the padding needs
        key = _mask_key(method, side)
        valid, size = counts[side]
        if key is None or valid is None or valid == size:
            continue
        if opts.get(key) is None:
            opts[key] = np.ones(valid, bool)
    for key, sides in _PER_POINT.items():
        value = opts.get(key)
        if value is None:
            continue
        arr = np.asarray(value)
        if arr.ndim == 0:
            continue
        for axis, side in enumerate(sides):
            valid, size = counts[side]
            if size is None or arr.shape[axis] != valid:
                continue
            widths = [(0, 0)] * arr.ndim
            widths[axis] = (0, size - valid)
            arr = np.pad(arr, widths, constant_values=False if arr.dtype == bool else 0)
        opts[key] = arr
    px = _pad_cloud(np.asarray(x_nd), N)
    py = _pad_cloud(np.asarray(y_md), M)
    pxs = pxu = pys = pyv = None
    if xs is not None:
        pxs, pxu = _pad_cloud(np.asarray(xs), K), _pad_cloud(np.asarray(xu), K)
        pys, pyv = _pad_cloud(np.asarray(ys), L), _pad_cloud(np.asarray(yv), L)
    return (jnp.asarray(px, dt), jnp.asarray(py, dt),
            *(None if a is None else jnp.asarray(a, dt) for a in (pxs, pxu, pys, pyv)),
            opts, (n, m, k, l))


def _unpad(reg, n, m, k, l):
    """The correspondences and source mask at the caller's sizes; the warps keep the bucket's
    padded centres (zero weights), so applying them compiles once per bucket too."""
    host = lambda a, *idx: jnp.asarray(np.asarray(a)[idx])
    ncorr = reg.normal_correspondence
    if ncorr is not None:
        ncorr = host(ncorr, slice(0, k), slice(0, k if reg.method == "tpsn" else l))
    m_cols = n if reg.method in KNOWN_CORRESPONDENCE else m
    return dataclasses.replace(reg, correspondence=host(reg.correspondence, slice(0, n),
                                                        slice(0, m_cols)),
                               normal_correspondence=ncorr,
                               source_mask=host(reg.source_mask, slice(0, n)))


def _eager_checks(method, x_nd, y_md, xs, xu, ys, yv, opts):
    """The functional API's value checks, run on the unpadded arguments before the jit."""
    params = inspect.signature(_FUNCTIONS[method]).parameters
    sizes = {"x_mask": x_nd.shape[0], "y_mask": y_md.shape[0],
             "x_normal_mask": None if xs is None else xs.shape[0],
             "y_normal_mask": None if ys is None else ys.shape[0]}

    def get(key):
        value = opts.get(key, params[key].default)
        if value is None and sizes.get(key) is not None:
            # a host array: jnp.ones((n,)) would compile a broadcast for every new size
            return np.ones(sizes[key], bool)
        return value

    if method == "auto":
        anneal.validate_auto_args(x_nd, y_md, *(get(k) for k in (
            "x_mask", "y_mask", "n_iter", "em_iter", "bend_init", "bend_final", "temp_init",
            "temp_spacing", "rot_coef", "outlier_prior", "prior_power", "outlier_frac",
            "sinkhorn_iters", "init", "temp_ratio")))
        return
    anneal.validate_rpm_args(x_nd, y_md, *(get(k) for k in (
        "x_mask", "y_mask", "n_iter", "em_iter", "bend_init", "bend_final", "temp_init",
        "temp_final", "rot_coef", "outlier_prior", "outlier_frac", "sinkhorn_iters")))
    dt = x_nd.dtype
    if "log_prior" in params:
        validate.log_prior(get("log_prior"), x_nd.shape[0], y_md.shape[0], dt)
    if xs is not None:
        normal_anneal._validate_normals(x_nd, y_md, xs, xu, ys, yv, get("x_normal_mask"),
                                        get("y_normal_mask"))
    if method == "tpsn-rpm":
        normal_anneal.validate_normal_params(*(get(k) for k in (
            "normal_temp_init", "normal_temp_final", "beta_init", "beta_final",
            "normal_outlier_prior", "normal_outlier_frac")), dt)
    for key in ("beta", "eps"):
        if key in params:
            validate.positive_scalar(get(key), key, dt)
    if "normal_gate" in params:
        validate.scalar(get("normal_gate"), "normal_gate", dt, positive=False)


def _check_extent(method, x_nd, y_md, normalize):
    """Errors and warnings for clouds whose extent makes the defaults meaningless."""
    if not (validate.is_concrete(x_nd) and validate.is_concrete(y_md)):
        return
    x, y = np.asarray(x_nd, float), np.asarray(y_md, float)
    ext_x = float(np.max(np.ptp(x, axis=0)))
    ext_y = float(np.max(np.ptp(y, axis=0)))
    both = float(np.max(np.ptp(np.concatenate([x, y]), axis=0)))
    if both == 0.0 and method not in KNOWN_CORRESPONDENCE:
        raise ValueError("source and target are all one point: nothing to register")
    small, big = min(ext_x, ext_y), max(ext_x, ext_y)
    if big > 0 and small < big / 20.0:
        warnings.warn(f"the source spans {ext_x:.3g} and the target {ext_y:.3g} (largest side): "
                      "a factor of more than 20; are they in the same units?", stacklevel=3)
    if not normalize and method != "auto" and not (1e-2 <= both <= 1e2):
        warnings.warn(f"normalize=False: the clouds span {both:.3g} units but the defaults of "
                      f"method={method!r} are for metre-scale scenes (temperatures in m^2); "
                      "use normalize=True (the default) or scale the hyper-parameters",
                      stacklevel=3)


def _check_matched(reg, n, m):
    """Warns when (almost) no point found a correspondence: the warp is then near its init."""
    if reg.method in KNOWN_CORRESPONDENCE or not validate.is_concrete(reg.correspondence):
        return
    mass = float(np.sum(np.asarray(reg.correspondence, float)))
    if not np.isfinite(mass):
        warnings.warn("the registration produced non-finite correspondences", stacklevel=3)
    elif mass < 0.1 * min(n, m):
        warnings.warn(f"only {mass:.3g} of min(n, m) = {min(n, m)} points were matched (the rest "
                      "went to the outliers): the warp stays near its initial affine map; the "
                      "temperature schedule or outlier prior does not fit these clouds",
                      stacklevel=3)


def register(source, target, *, method: str = "auto", source_normals=None,
             target_normals=None, source_sites=None, target_sites=None, normalize: bool = True,
             normal_radius: Optional[float] = None, pad: bool = True, buckets=None,
             **options) -> Registration:
    r"""Registers ``source`` onto ``target``; the result warps any points.

    Methods (``method=``):

    ============================ ===============================================
    ``"auto"`` (default)         robust, unit-free TPS-RPM
                                 (:func:`~tpsn_jax.tps_rpm_auto`: final
                                 temperature from the point spacing, outlier
                                 fraction estimated, defaults tuned on
                                 synthetic clouds with outliers and occlusion)
    ``"tps"``                    known correspondences ``source[i] <-> target[i]``
                                 (:func:`~tpsn_jax.fit_tps`; default ``bend_coef=1e-4``)
    ``"tps-rpm"``                TPS-RPM (:func:`~tpsn_jax.tps_rpm`)
    ``"tps-rpm-bij"``            bidirectional TPS-RPM (:func:`~tpsn_jax.tps_rpm_bij`)
    ``"tpsn"``                   known point and normal correspondences
                                 (:func:`~tpsn_jax.fit_tpsn`)
    ``"tpsn-rpm"``               TPSN-RPM, paper Algorithm 2 (:func:`~tpsn_jax.tpsn_rpm`)
    ``"tps-rpm-then-tpsn"``      baseline (:func:`~tpsn_jax.tps_rpm_then_tpsn`)
    ``"tps-rpma"``               baseline with artificial points
                                 (:func:`~tpsn_jax.tps_rpma`, default ``eps=0.01``)
    ============================ ===============================================

    **Units.**  By default (``normalize=True``) both clouds are mapped to the
    unit box (centre and largest side of their union's bounding box),
    registered there with every hyper-parameter in unit-box units, and the
    warp is rewritten exactly on the original coordinates: metres,
    millimetres or any 2-D units give the same relative result.  The
    functional API (:func:`~tpsn_jax.tps_rpm`, :func:`~tpsn_jax.tps_rpm_bij`,
    ...) keeps the reference's metre units.  Clouds all at one point raise
    ``ValueError``; a source and target whose extents differ by more than 20x,
    or ``normalize=False`` on clouds far from metre scale, warn; so does a
    result where almost no point found a correspondence.

    **Shapes.**  With ``pad=True`` (default) the clouds (and normal sites)
    are padded to bucket sizes with masks and the whole registration is one
    compiled program per method, option set and bucket: a stream of clouds of
    varying size compiles once per bucket.  The target is padded to
    :func:`tpsn_jax.clouds.bucket_size` (two buckets per octave), the source,
    whose TPS solve is cubic in its size, to finer buckets (eight per octave,
    at most 1.125x padding); ``buckets`` sets both.  Padded points carry no mass; the result
    equals the unpadded registration up to float rounding.  ``warp`` and
    ``inverse`` keep the padded centres (with zero weights).

    Normal methods need normals: ``(n, d)`` arrays (one per point, sites =
    the points), ``(k, d)`` arrays with ``*_sites``, or ``"auto"`` (PCA
    normals within ``normal_radius``, default 4 times the median point
    spacing, oriented away from the centroid; if any sign is ambiguous the
    methods that can are run with ``sign_invariant=True``).

    Args:
      source: ``(n, d)`` source (demonstration) cloud, numpy or JAX, ``d`` in
        {2, 3}, any units.
      target: ``(m, d)`` target (test) cloud in the same units (``m = n`` for
        ``tps``/``tpsn``).
      method: one of the names above (``_`` accepted for ``-``).
      source_normals, target_normals: see above (``tpsn``: ``target_normals``
        is the ``(k, d)`` image of each source normal).
      source_sites, target_sites: ``(k, d)`` normal sites (default the points).
      normalize: register in the unit box and map the result back (see
        above); False runs the method in the caller's units (lfd's defaults
        are for metres).  ``"auto"`` always works in the unit box.
      normal_radius: PCA radius for ``"auto"`` normals (cloud units).
      pad: pad to size buckets (see above).
      buckets: bucket sizes (default :func:`~tpsn_jax.clouds.bucket_size`'s).
      **options: passed on to the method's function (``n_iter``,
        ``bend_init``, ``temp_final``, ``x_mask``, ``bend_coef``, ...);
        unknown names raise ``TypeError``.

    Returns:
      A :class:`Registration`.

    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(size=(30, 3))     # (30, 3) points, any units
    >>> reg = register(x, x + 0.01, n_iter=5)                  # the target: x shifted by 0.01
    >>> reg.transform(np.zeros((2, 3))).shape                  # the warp applies to any points
    (2, 3)
    >>> bool(np.abs(np.asarray(reg.transform(x)) - (x + 0.01)).max() < 0.01)
    True
    """
    method, x_nd, y_md, xs, xu, ys, yv, opts = _prepare(
        method, source, target, source_normals, target_normals, source_sites, target_sites,
        normal_radius, options)
    _check_extent(method, x_nd, y_md, bool(normalize))
    concrete = all(validate.is_concrete(a) for a in (x_nd, y_md)) and all(
        validate.is_concrete(v) for v in opts.values() if isinstance(v, jax.Array))
    if not (pad and concrete) or method in KNOWN_CORRESPONDENCE:
        # inside the caller's jit the shapes are the caller's; known correspondences: one solve
        return _call(method, x_nd, y_md, xs, xu, ys, yv, opts, bool(normalize))
    _eager_checks(method, x_nd, y_md, xs, xu, ys, yv, opts)
    px, py, pxs, pxu, pys, pyv, popts, (n, m, k, l) = _pad_problem(
        method, x_nd, y_md, xs, xu, ys, yv, opts, buckets)
    static, dyn = _split_options(popts)
    reg = _jitted_call(method, px, py, pxs, pxu, pys, pyv, dyn, static=static,
                       normalize=bool(normalize))
    reg = _unpad(reg, n, m, k, l)
    _check_matched(reg, n, m)
    return reg


def _as_list(value, count, name):
    if value is None or isinstance(value, str):
        return [value] * count
    if isinstance(value, (list, tuple)) or (hasattr(value, "ndim") and value.ndim == 3):
        items = list(value)
        if len(items) != count:
            raise ValueError(f"{name} must have one entry per source ({count}), got {len(items)}")
        return items
    raise ValueError(f"{name} must be a list with one (k, d) array per source")


def _batched(fn, mesh):
    """``vmap(fn)``, or its sharded form over ``mesh``."""
    if mesh is None:
        return jax.vmap(fn)
    from tpsn_jax._src import sharding

    return sharding.sharded_vmap(fn, mesh)


def register_batch(sources, target, *, method: str = "auto", source_normals=None,
                   target_normals=None, source_sites=None, target_sites=None,
                   normalize: bool = True, normal_radius: Optional[float] = None,
                   buckets=None, mesh=None, **options) -> Registration:
    """Registers many sources (demonstrations) against one target in one ``vmap``.

    Sources (and their normal sites) of different sizes are padded to one
    bucket size with masks (:func:`tpsn_jax.clouds.pad_clouds`); padded
    points carry no mass, so every item equals :func:`register` on the
    unpadded source (up to float rounding).

    Args:
      sources: a list of ``(n_i, d)`` clouds, or a ``(b, n, d)`` array.
      target: ``(m, d)`` cloud.
      source_normals, source_sites: lists with one entry per source (or
        ``"auto"``); ``target_normals``/``target_sites`` as in :func:`register`.
      buckets: bucket sizes for the padding (default powers of two).
      mesh: optional 1-D device mesh (:func:`tpsn_jax.batch_mesh`): the
        sources are split across its devices (``shard_map``), with results
        equal to the single-device ``vmap``.
      method, normalize, normal_radius, **options: as in :func:`register`
        (``x_mask`` / ``mask`` / ``x_normal_mask`` are set by the padding).

    Returns:
      A :class:`Registration` with a leading batch axis ``b`` on every array;
      ``reg[i]`` is the i-th, ``reg.transform(p)`` is ``(b, ..., d)``.
    """
    method = _check_method(method)
    for key in ("x_mask", "mask", "x_normal_mask", "normal_mask"):
        if key in options:
            raise TypeError(f"register_batch sets {key!r} from the padding; pass unpadded clouds")
    if isinstance(sources, (jax.Array, np.ndarray)) and getattr(sources, "ndim", 0) == 3:
        sources = list(np.asarray(sources))
    if not isinstance(sources, (list, tuple)) or not sources:
        raise ValueError("sources must be a non-empty list of (n, d) clouds or a (b, n, d) array")
    count = len(sources)
    normal_list = _as_list(source_normals, count, "source_normals")
    site_list = _as_list(source_sites, count, "source_sites")
    prepared = [_prepare(method, s, target, nrm, target_normals, st, target_sites, normal_radius,
                         dict(options)) for s, nrm, st in zip(sources, normal_list, site_list)]
    _, _, y_md, _, _, ys, yv, opts = prepared[0]
    if any(p[7].get("sign_invariant") for p in prepared):
        opts["sign_invariant"] = True
    dt = y_md.dtype
    if method in KNOWN_CORRESPONDENCE:  # one target row per source row: no padding possible
        if len({p[1].shape[0] for p in prepared}) != 1:
            raise ValueError(f"method={method!r} needs sources of one size (the target's)")
        size = prepared[0][1].shape[0]
    else:
        size = clouds.bucket_size(max(p[1].shape[0] for p in prepared), buckets)
    pad = clouds.pad_clouds([np.asarray(p[1]) for p in prepared], size=size, dtype=dt)
    x_bnd, mask_bn = jnp.asarray(pad.points), jnp.asarray(pad.mask)
    mask_key = "mask" if method in KNOWN_CORRESPONDENCE else "x_mask"
    y_bmd = jnp.stack([p[2] for p in prepared])  # the target (tps/tpsn: one copy per source)
    if method in NORMAL_METHODS:
        ksize = (prepared[0][3].shape[0] if method == "tpsn" else
                 clouds.bucket_size(max(p[3].shape[0] for p in prepared), buckets))
        spad = clouds.pad_clouds([np.asarray(p[3]) for p in prepared], size=ksize, dtype=dt)
        npad = clouds.pad_clouds([np.asarray(p[4]) for p in prepared], size=ksize, dtype=dt)
        nmask_key = "normal_mask" if method == "tpsn" else "x_normal_mask"
        # tpsn: the target normals are one per source normal; else the shared target's
        yv_b = (jnp.stack([p[6] for p in prepared]) if method == "tpsn" else
                jnp.broadcast_to(yv, (count,) + yv.shape))

        def one(x, mx, y, xs, xu, mk, yv_):
            o = dict(opts, **{mask_key: mx, nmask_key: mk})
            return _call(method, x, y, xs, xu, xs if method == "tpsn" else ys, yv_, o,
                         bool(normalize))

        out = _batched(one, mesh)(x_bnd, mask_bn, y_bmd, jnp.asarray(spad.points),
                                  jnp.asarray(npad.points), jnp.asarray(spad.mask), yv_b)
    else:
        out = _batched(lambda x, mx, y: _call(method, x, y, None, None, None, None,
                                              dict(opts, **{mask_key: mx}), bool(normalize)),
                       mesh)(x_bnd, mask_bn, y_bmd)
    return dataclasses.replace(out, batch_shape=(count,))
