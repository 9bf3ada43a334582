r"""The result of every registration: :class:`Registration`, a pytree that warps anything and saves.

``warp`` applies to *any* points (not only the source), with Jacobians,
normals, poses and vectors; ``save``/``load`` use a pickle-free ``.npz``.
With ``normalize=True`` the clouds were registered in the unit box
``p' = (p - c) / s`` (``c`` the centre of the union's bounding box, ``s`` its
largest side) and the warp ``p -> s f((p - c) / s) + c`` is rewritten exactly
as a spline of the same type on the original coordinates (:func:`denormalize`:
the kernels are homogeneous; ``r^2 log r`` up to a term the side conditions
turn into a constant).  Normals are unchanged by the uniform scaling.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import anneal, clouds, normal_anneal, normals, tps, trajectory, validate
from tpsn_jax._src.config import KNOWN_CORRESPONDENCE, METHODS
from tpsn_jax._src.linalg import einsum, mm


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
      source_index, target_index: with ``max_points`` subsampling, the
        ``(n_s,)`` / ``(m_s,)`` indices of the subsets ``correspondence``
        is between; else None.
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
    source_index: Optional[jax.Array] = None
    target_index: Optional[jax.Array] = None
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

    def transform_normals(self, points, normals, *, unit_length: bool = True) -> jax.Array:
        """Normals at ``points`` mapped as in the paper (eq. 9): ``J_f(p) u``, rescaled to
        unit length if ``unit_length`` (``(..., d)``)."""
        out = self._map(lambda w, p, u: trajectory.push_forward(w, p, u, "normals"),
                        self._points(points), normals)
        if unit_length:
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
                     "source_mask", "source_index", "target_index"):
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
            for name in ("source_index", "target_index"):  # absent from older files
                fields[name] = _decode(flat, name) if name + ".type" in flat else None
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


# ---- boundary helpers ---------------------------------------------------------------------
def _pad_cloud(arr, size):
    """Rows padded by repeating the first row (finite, masked out)."""
    arr = np.asarray(arr)
    out = np.empty((size,) + arr.shape[1:], arr.dtype)
    out[:len(arr)] = arr
    out[len(arr):] = arr[0]
    return out


def _user_stacklevel() -> int:
    """The ``warnings.warn`` stacklevel of the first frame outside this package (the caller)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(root):
        frame, level = frame.f_back, level + 1
    return level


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
                      "a factor of more than 20; are they in the same units?", stacklevel=_user_stacklevel())
    if not normalize and method != "auto" and not (1e-2 <= both <= 1e2):
        warnings.warn(f"normalize=False: the clouds span {both:.3g} units but the defaults of "
                      f"method={method!r} are for metre-scale scenes (temperatures in m^2); "
                      "use normalize=True (the default) or scale the hyper-parameters",
                      stacklevel=_user_stacklevel())


def _check_matched(reg, n, m):
    """Warns when (almost) no point found a correspondence: the warp is then near its init."""
    if reg.method in KNOWN_CORRESPONDENCE or not validate.is_concrete(reg.correspondence):
        return
    mass = float(np.sum(np.asarray(reg.correspondence, float)))
    if not np.isfinite(mass):
        warnings.warn("the registration produced non-finite correspondences", stacklevel=_user_stacklevel())
    elif mass < 0.1 * min(n, m):
        warnings.warn(f"only {mass:.3g} of min(n, m) = {min(n, m)} points were matched (the rest "
                      "went to the outliers): the warp stays near its initial affine map; the "
                      "temperature schedule or outlier prior does not fit these clouds",
                      stacklevel=_user_stacklevel())
