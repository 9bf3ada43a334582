"""Point clouds in and out: loading, mesh sampling, downsampling, normals, normal sites, padding.

Everything here is host-side NumPy preprocessing (float64 internally, float32
out unless asked): it runs once per scene before registration, so it is not
traced.  Units are whatever the files hold; the registration defaults assume
metres.

* :func:`load_cloud` reads ``.ply``, ``.obj``, ``.stl``, ``.off`` (through
  trimesh; meshes give their vertices, or ``n_points`` surface samples),
  ``.npy``, ``.npz`` and whitespace-separated text (``.xyz``, ``.txt``,
  ``.pts``; 3 columns, or 6 with normals).
* :func:`sample_surface` samples a mesh's surface with face normals.
* :func:`voxel_downsample` keeps one centroid per occupied voxel.
* :func:`estimate_normals` fits PCA normals within a radius and orients them
  (towards a viewpoint, or away from the centroid), flagging normals whose
  sign the rule cannot decide.
* :func:`select_normal_sites` is the paper's site selection (e.g. table points
  within 5 cm of any object point).
* :func:`pad_clouds` pads a list of clouds into one masked batch whose size is
  a bucket (powers of two by default), so a stream of clouds of different
  sizes recompiles only a few times.
"""

from __future__ import annotations

import os
from typing import NamedTuple, Optional, Sequence

import numpy as np

from tpsn_jax._src import validate
from tpsn_jax._src.cloud import Cloud

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
TEXT_SUFFIXES = (".xyz", ".txt", ".pts", ".csv")
ARRAY_SUFFIXES = (".npy", ".npz")


def _io_cloud(points, normals=None) -> Cloud:
    """A :class:`tpsn_jax.Cloud` of host arrays: every row valid, normals (if any) at the points."""
    points = np.asarray(points)
    mask = np.ones(points.shape[0], bool)
    if normals is None:
        return Cloud(points, mask)
    return Cloud(points, mask, points, np.asarray(normals), mask.copy())


def with_normals(points, radius: Optional[float] = None, *, viewpoint=None,
                 return_ambiguous: bool = False):
    """A :class:`tpsn_jax.Cloud` with PCA normals at every point (for the normal methods).

    Args:
      points: ``(n, d)`` cloud, any units.
      radius: PCA neighbourhood radius in the cloud's units (default 4 times
        the median nearest-neighbour spacing, a radius that sees a patch).
      viewpoint: optional ``(d,)`` point the normals face (default: away from
        the centroid; see :func:`estimate_normals`).
      return_ambiguous: also return which normals' signs the orientation
        rule could not decide.

    Returns:
      A cloud with ``sites`` = the points and the estimated unit ``normals``;
      with ``return_ambiguous=True`` the pair ``(cloud, ambiguous)``,
      ``ambiguous`` an ``(n,)`` bool array, True where the sign is a guess
      (the normal is nearly perpendicular to the direction from the centroid
      or to the viewpoint, or too few neighbours fix a plane: the
      :attr:`Normals.ambiguous` flag of :func:`estimate_normals`).  When any
      is True, pass ``sign_invariant=True`` to ``"tpsn-rpm"`` and
      ``"tps-rpm-then-tpsn"`` (they then treat ``u`` and ``-u`` as one
      normal); a flat table seen from its own centroid is the usual case.

    >>> import numpy as np
    >>> table = np.c_[np.random.default_rng(0).uniform(size=(50, 2)), np.zeros(50)]
    >>> cloud, ambiguous = with_normals(table, return_ambiguous=True)
    >>> bool(ambiguous.any())   # the centroid lies in the plane: no side is "outside"
    True
    """
    pts = _points_array(points, "points")
    if pts.shape[0] < 3:
        raise ValueError(f"points must be (n, d) with n >= 3, got shape {pts.shape}")
    if not isinstance(return_ambiguous, (bool, np.bool_)):
        raise TypeError(f"return_ambiguous must be True or False, got {return_ambiguous!r}")
    rad = auto_normal_radius(pts) if radius is None else float(radius)
    est = estimate_normals(pts, rad, orient="centroid" if viewpoint is None else "viewpoint",
                           viewpoint=viewpoint)
    dtype = np.asarray(points).dtype if np.issubdtype(np.asarray(points).dtype, np.floating) else float
    cloud = _io_cloud(pts.astype(dtype), est.normals.astype(dtype))
    return (cloud, np.asarray(est.ambiguous, bool)) if return_ambiguous else cloud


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


class Normals(NamedTuple):
    """PCA normals.

    Attributes:
      normals: ``(n, d)`` unit normals (the orientation rule applied).
      ambiguous: ``(n,)`` bool, True where the sign is not decided by the
        rule (the normal is nearly perpendicular to the direction to the
        viewpoint / from the centroid, no rule was given, or fewer than
        ``d`` neighbours fix a plane).  Pass ``sign_invariant=True`` to the
        normal methods when any are ambiguous.
    """

    normals: np.ndarray
    ambiguous: np.ndarray


class PaddedClouds(NamedTuple):
    """A masked batch of clouds.

    Attributes:
      points: ``(b, N, d)`` clouds padded to the bucket size ``N`` (padding
        repeats each cloud's first point, so padded rows stay finite).
      mask: ``(b, N)`` bool, False on padding.
      sizes: ``(b,)`` int, the number of valid points of each cloud.
    """

    points: np.ndarray
    mask: np.ndarray
    sizes: np.ndarray


def atomic_write(path, write) -> None:
    """Calls ``write(file)`` on a temporary file next to ``path``, then renames it to ``path``.

    A failure (or an interrupt) leaves ``path`` as it was and removes the temporary file.
    """
    import tempfile

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"cannot write {path}: the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp",
                               dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _points_array(value, name, dims=(2, 3)) -> np.ndarray:
    if np.iscomplexobj(value):
        raise TypeError(f"{name} must be real, got complex values")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a real (n, d) array, got {type(value).__name__}") from err
    if arr.ndim != 2 or arr.shape[1] not in dims:
        raise ValueError(f"{name} must be (n, d) with d in {dims}, got shape {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty: got shape {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        raise ValueError(f"{name} contains NaN or inf (rows {bad[:5].tolist()})")
    return arr


def _positive(value, name) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a positive number, got {type(value).__name__}")
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be > 0, got {v}")
    return v


def _unit(v):
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(norm > 0, norm, 1.0)


def load_mesh(path):
    """Loads a mesh file (``.ply``, ``.obj``, ``.stl``, ``.off``, ...) as a ``trimesh.Trimesh``.

    Scenes with several geometries are concatenated into one mesh.

    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: the file holds no triangles.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types on malformed files
        raise ValueError(f"could not read a mesh from {path}: {err}") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path} holds no triangles (a point cloud? use load_cloud)")
    _check_mesh(loaded, path)
    return loaded


def sample_surface(mesh, n_points: int, *, seed: int = 0, even: bool = False) -> Cloud:
    """Samples ``n_points`` points on a mesh's surface, each with its face's unit normal.

    Args:
      mesh: a ``trimesh.Trimesh`` (or a path, loaded with :func:`load_mesh`).
      n_points: number of samples (area-weighted, random with ``seed``).
      seed: random seed (deterministic output).
      even: if True, rejection-sample for a roughly even spacing (may return
        fewer points than asked).

    Returns:
      A :class:`Cloud` with float64 ``(n_points, 3)`` points and normals.
    """
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        mesh = load_mesh(mesh)
    n_points = validate.count(n_points, "n_points")

    validate.dense_memory(96.0 * int(n_points), f"sampling n_points={int(n_points)}",
                          "ask for fewer samples")
    _check_mesh(mesh, "mesh")
    if even:
        pts, faces = trimesh.sample.sample_surface_even(mesh, int(n_points), seed=seed)
    else:
        pts, faces = trimesh.sample.sample_surface(mesh, int(n_points), seed=seed)
    return _io_cloud(np.asarray(pts, float), _unit(np.asarray(mesh.face_normals[faces], float)))


def _check_mesh(mesh, name) -> None:
    """Finite vertices and face indices inside the vertex table."""
    verts = np.asarray(mesh.vertices, float)
    if verts.size and not np.all(np.isfinite(verts)):
        bad = np.flatnonzero(~np.all(np.isfinite(verts), axis=1))
        raise ValueError(f"{name} has NaN or inf vertices (rows {bad[:5].tolist()})")
    faces = np.asarray(mesh.faces)
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"{name} has face indices outside its {len(verts)} vertices "
                         f"(range {int(faces.min())}..{int(faces.max())})")


def load_cloud(path, *, n_points: Optional[int] = None, seed: int = 0) -> Cloud:
    """Reads a point cloud (with normals when the file has them).

    Column rules (``.npy`` and text): 2 columns are 2-D points, 3 are 3-D
    points, 6 are 3-D points with normals in the last 3 (non-zero, renormalised),
    4 are 2-D points with normals only when the last two columns are unit vectors
    (``| |n| - 1 | < 1e-2`` on every row; otherwise ``x y z intensity`` is
    assumed and refused); any other count is refused.  A CSV field left empty
    and rows of different lengths are refused with the row number.

    Meshes (``.ply`` / ``.obj`` / ``.stl`` / ``.off``): with ``n_points``,
    that many surface samples with face normals (:func:`sample_surface`);
    without, the vertices with trimesh's vertex normals.  A ``.ply`` without
    faces is read as a point cloud.  ``.npy``: an ``(n, d)`` array, or
    ``(n, 2d)`` with normals in the last columns.  ``.npz``: the arrays
    ``points`` (else ``source``, else the first array) and ``normals`` if
    present.  Text (``.xyz``, ``.txt``, ``.pts``, ``.csv``): rows of 3
    coordinates, or 6 with normals (commas or whitespace).

    Args:
      path: file path.
      n_points: number of surface samples for meshes (None: vertices).
      seed: sampling seed.

    Returns:
      A :class:`Cloud` (float64 arrays).

    Raises:
      FileNotFoundError: missing file (``IsADirectoryError`` for a folder).
      ValueError: unknown suffix, or contents that are not a finite real cloud
        (empty, truncated or corrupt files, complex or object arrays, headers
        claiming more data than the file holds, bad face indices, NaN
        vertices); the message names the file.
      MemoryError: ``n_points`` samples would not fit in memory.
    """
    import struct
    import zipfile

    path = os.fspath(path)
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a folder, not a point-cloud file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    if n_points is not None:
        n_points = validate.count(n_points, "n_points")

        validate.dense_memory(96.0 * int(n_points), f"sampling n_points={int(n_points)}",
                              "ask for fewer samples")
    try:
        return _load_cloud(path, n_points, seed)
    except (ValueError, TypeError) as err:
        if path in str(err):
            raise ValueError(str(err)) from err
        raise ValueError(f"{path}: {err}") from err
    except (EOFError, zipfile.BadZipFile, IndexError, KeyError, UnicodeError, struct.error,
            MemoryError, OverflowError) as err:
        raise ValueError(f"could not read {path}: {type(err).__name__}: {err}") from err
    except OSError as err:
        if isinstance(err, (FileNotFoundError, IsADirectoryError, PermissionError)):
            raise
        raise ValueError(f"could not read {path}: {err}") from err


def _real_table(arr, path) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind not in "biuf":
        kind = "complex" if arr.dtype.kind == "c" else str(arr.dtype)
        raise ValueError(f"{path} holds {kind} values, not real coordinates")
    return arr


def _load_cloud(path, n_points, seed) -> Cloud:
    suffix = os.path.splitext(path)[1].lower()
    if suffix in MESH_SUFFIXES:
        import trimesh

        try:
            loaded = trimesh.load(path, process=False)
        except Exception as err:
            raise ValueError(f"could not read {path}: {err}") from err
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_geometry() if hasattr(loaded, "to_geometry") else loaded.dump(concatenate=True)
        if isinstance(loaded, trimesh.PointCloud):
            pts = np.asarray(loaded.vertices, float)
            return _io_cloud(_points_array(pts, path), None)
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
            raise ValueError(f"{path} holds no points")
        _check_mesh(loaded, path)
        if n_points is not None:
            return sample_surface(loaded, n_points, seed=seed)
        pts = np.asarray(loaded.vertices, float)
        nrm = _unit(np.asarray(loaded.vertex_normals, float)) if len(loaded.faces) else None
        return _io_cloud(_points_array(pts, path), nrm)
    if suffix == ".npy":
        if os.path.getsize(path) == 0:
            raise ValueError(f"{path} is empty")
        # memory-mapped first: a header claiming more data than the file holds fails here
        arr = np.load(path, allow_pickle=False, mmap_mode="r")
        return _split_columns(np.array(_real_table(arr, path)), path)
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            keys = list(data.keys())
            if not keys:
                raise ValueError(f"{path} holds no arrays")
            key = next((k for k in ("points", "source", "cloud") if k in keys), keys[0])
            pts = _points_array(_real_table(data[key], f"{path}['{key}']"), f"{path}['{key}']")
            nrm = None
            if "normals" in keys:
                nrm = _points_array(_real_table(data["normals"], f"{path}['normals']"),
                                    f"{path}['normals']")
                if nrm.shape != pts.shape:
                    raise ValueError(f"{path}: normals {nrm.shape} do not match points {pts.shape}")
                nrm = _unit(nrm)
            return _io_cloud(pts, nrm)
    if suffix in TEXT_SUFFIXES:
        rows = []
        with open(path) as fh:
            for number, line in enumerate(fh, 1):
                if not line.strip() or line.lstrip().startswith("#"):
                    continue
                fields = ([f.strip() for f in line.split(",")] if "," in line
                          else line.split())
                if "" in fields:
                    raise ValueError(f"{path} line {number}: an empty field")
                if rows and len(fields) != len(rows[0]):
                    raise ValueError(f"{path} line {number}: {len(fields)} columns, the first "
                                     f"row has {len(rows[0])}")
                try:
                    rows.append([float(f) for f in fields])
                except ValueError as err:
                    raise ValueError(f"{path} line {number} is not a table of numbers: {err}"
                                     ) from None
        if not rows:
            raise ValueError(f"{path} holds no rows of numbers")
        return _split_columns(np.array(rows, dtype=float), path)
    raise ValueError(f"unknown point-cloud format {suffix!r} for {path}; expected one of "
                     f"{MESH_SUFFIXES[:4] + ARRAY_SUFFIXES + TEXT_SUFFIXES}")


def _split_columns(arr, path) -> Cloud:
    """The column rules of :func:`load_cloud`."""
    arr = np.asarray(arr, float)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3, 4, 6):
        raise ValueError(f"{path}: expected rows of 2 or 3 coordinates (4 or 6 with normals), "
                         f"got an array of shape {tuple(arr.shape)}")
    if arr.shape[1] in (2, 3):
        return _io_cloud(_points_array(arr, path), None)
    d = arr.shape[1] // 2
    pts = _points_array(arr[:, :d], path)
    nrm = _points_array(arr[:, d:], f"{path} (normal columns)")
    norm = np.linalg.norm(nrm, axis=1)
    if d == 2 and not np.all(np.abs(norm - 1.0) < 1e-2):
        raise ValueError(f"{path}: 4 columns are read as 2-D points with unit normals, but "
                         f"columns 3-4 are not unit vectors (x y z + a scalar such as "
                         f"intensity?): keep only the coordinate columns")
    if np.any(norm == 0):
        raise ValueError(f"{path}: zero-length normals in rows "
                         f"{np.flatnonzero(norm == 0)[:5].tolist()}")
    return _io_cloud(pts, _unit(nrm))


def save_cloud(path, points, normals=None) -> None:
    """Writes a cloud: ``.npy`` (points, or points and normals side by side), ``.npz``
    (``points``, ``normals``), text (``.xyz`` / ``.txt``; 3 or 6 columns) or ``.ply``.

    Written atomically (:func:`atomic_write`): a failure leaves no partial file."""
    path = os.fspath(path)
    pts = _points_array(points, "points")
    nrm = None if normals is None else _points_array(normals, "normals")
    if nrm is not None and nrm.shape != pts.shape:
        raise ValueError(f"normals must have the shape of points {pts.shape}, got {nrm.shape}")
    suffix = os.path.splitext(path)[1].lower()
    table = pts if nrm is None else np.concatenate([pts, nrm], axis=1)
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a folder; give a file name")
    if suffix == ".npy":
        write = lambda fh: np.save(fh, table)  # noqa: E731
    elif suffix == ".npz":
        write = lambda fh: np.savez(fh, points=pts, **({} if nrm is None else {"normals": nrm}))  # noqa: E731
    elif suffix in TEXT_SUFFIXES:
        write = lambda fh: np.savetxt(fh, table, fmt="%.9g")  # noqa: E731
    elif suffix == ".ply":
        import trimesh

        if pts.shape[1] != 3:
            raise ValueError("a .ply cloud needs 3-D points")
        write = lambda fh: fh.write(trimesh.PointCloud(pts).export(file_type="ply"))  # noqa: E731
    else:
        raise ValueError(f"unknown output format {suffix!r}; use .npy, .npz, .xyz/.txt or .ply")
    atomic_write(path, write)


def voxel_downsample(points, voxel_size: float, *, normals=None):
    """One point per occupied voxel: the centroid of the points inside it.

    Args:
      points: ``(n, d)`` cloud.
      voxel_size: voxel edge length (cloud units), ``> 0``; the grid is
        anchored at the cloud's minimum corner.
      normals: optional ``(n, d)`` normals, averaged per voxel and
        renormalised (a voxel whose normals cancel keeps its first normal).

    Returns:
      ``(k, d)`` centroids in order of first appearance (and ``(k, d)``
      normals when given, as a :class:`Cloud`; else just the array).
    """
    pts = _points_array(points, "points")
    size = _positive(voxel_size, "voxel_size")
    extent = float(np.max(pts.max(axis=0) - pts.min(axis=0)))
    if extent / size > 2.0 ** 52:  # integer voxel keys would overflow / lose points
        raise ValueError(f"voxel_size={size:.3g} is too small for the cloud's extent "
                         f"{extent:.3g}: use voxel_size >= extent / 2**52 = {extent / 2**52:.3g}")
    keys = np.floor((pts - pts.min(axis=0)) / size).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first)  # voxels in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    label = rank[inverse]
    k = len(first)
    count = np.bincount(label, minlength=k).astype(float)
    cent = np.stack([np.bincount(label, pts[:, a], minlength=k) for a in range(pts.shape[1])], 1)
    cent /= count[:, None]
    if normals is None:
        return cent
    nrm = _points_array(normals, "normals")
    if nrm.shape != pts.shape:
        raise ValueError(f"normals must have the shape of points {pts.shape}, got {nrm.shape}")
    summed = np.stack([np.bincount(label, nrm[:, a], minlength=k) for a in range(pts.shape[1])], 1)
    fallback = nrm[first[order]]
    norm = np.linalg.norm(summed, axis=1, keepdims=True)
    out = np.where(norm > 1e-9 * count[:, None], summed / np.where(norm > 0, norm, 1.0), _unit(fallback))
    return _io_cloud(cent, out)


def _neighbour_blocks(pts, radius, block=1024):
    """Yields ``(rows, within)``: boolean ``(len(rows), n)`` neighbourhoods (chunked, O(n^2))."""
    r2 = radius * radius
    sq = np.sum(pts * pts, axis=1)
    for start in range(0, len(pts), block):
        rows = np.arange(start, min(start + block, len(pts)))
        d2 = sq[rows, None] + sq[None, :] - 2.0 * pts[rows] @ pts.T
        yield rows, d2 <= r2


def estimate_normals(points, radius: float, *, orient: Optional[str] = "centroid",
                     viewpoint=None, min_neighbors: int = 3,
                     ambiguity_cos: float = 0.1) -> Normals:
    """PCA normals: the least-variance axis of each point's neighbours within ``radius``.

    Orientation rules: ``"centroid"`` (default) points each normal away from
    the cloud's centroid (closed objects); ``"viewpoint"`` towards
    ``viewpoint`` (a sensor position: single-view scans, tables); None
    leaves the PCA sign and flags every normal as ambiguous.  A normal is
    also flagged when ``|cos|`` between it and the orientation direction is
    below ``ambiguity_cos`` (the rule barely decides), or when fewer than
    ``min_neighbors`` neighbours (the point included) fix a plane, in which
    case the normal falls back to the orientation direction itself.

    Neighbour search is brute force in blocks (``O(n^2)`` time, ``O(n)``
    memory per block): fine for the few thousand points registration uses;
    :func:`voxel_downsample` larger scans first.

    Args:
      points: ``(n, d)`` cloud, ``d`` in {2, 3}.
      radius: neighbourhood radius (cloud units), ``> 0``.
      orient: ``"centroid"``, ``"viewpoint"`` or None.
      viewpoint: ``(d,)`` sensor position for ``orient="viewpoint"``.
      min_neighbors: neighbours needed for a PCA normal (``>= d``).
      ambiguity_cos: threshold of the sign-ambiguity flag.

    Returns:
      :class:`Normals` with float64 ``(n, d)`` unit normals and the ``(n,)`` flag.
    """
    pts = _points_array(points, "points")
    n, d = pts.shape
    rad = _positive(radius, "radius")
    if orient not in ("centroid", "viewpoint", None):
        raise ValueError(f"orient must be 'centroid', 'viewpoint' or None, got {orient!r}")
    min_neighbors = validate.count(min_neighbors, "min_neighbors", d)
    if orient == "viewpoint":
        if viewpoint is None:
            raise ValueError("viewpoint is required with orient='viewpoint'")
        if np.iscomplexobj(viewpoint):
            raise TypeError("viewpoint must be real, got complex values")
        vp = np.asarray(viewpoint, float)
        if vp.shape != (d,) or not np.all(np.isfinite(vp)):
            raise ValueError(f"viewpoint must be a finite ({d},) point, got shape {vp.shape}")
        ref = _unit(vp[None, :] - pts)
    else:
        ref = _unit(pts - pts.mean(axis=0)[None, :])
    normals = np.zeros_like(pts)
    enough = np.zeros(n, bool)
    for rows, within in _neighbour_blocks(pts, rad):
        for r, nb in zip(rows, within):
            idx = np.flatnonzero(nb)
            if len(idx) < min_neighbors:
                continue
            q = pts[idx] - pts[idx].mean(axis=0)
            _, vecs = np.linalg.eigh(q.T @ q)
            normals[r] = vecs[:, 0]
            enough[r] = True
    fallback = np.where(np.linalg.norm(ref, axis=1, keepdims=True) > 0, ref,
                        np.eye(d)[d - 1][None, :])
    normals = np.where(enough[:, None], normals, fallback)
    cos = np.sum(normals * ref, axis=1)
    if orient is None:
        return Normals(_unit(normals), np.ones(n, bool))
    normals = np.where(cos[:, None] < 0, -normals, normals)
    ambiguous = (np.abs(cos) < ambiguity_cos) | ~enough
    return Normals(_unit(normals), ambiguous)


def select_normal_sites(points, near, radius: float = 0.05):
    """The paper's normal-site rule: the points within ``radius`` of any point of ``near``.

    For a tabletop scene, ``points`` is the table and ``near`` the object:
    the table normals next to the object are the ones that constrain it.

    Args:
      points: ``(n, d)`` candidate sites.
      near: ``(m, d)`` reference cloud (same units).
      radius: distance threshold (default 5 cm for metre clouds).

    Returns:
      ``(n,)`` bool mask of the selected sites.
    """
    pts = _points_array(points, "points")
    ref = _points_array(near, "near")
    if ref.shape[1] != pts.shape[1]:
        raise ValueError(f"near must be (m, {pts.shape[1]}) like points, got {ref.shape}")
    rad = _positive(radius, "radius")
    out = np.zeros(len(pts), bool)
    sq_ref = np.sum(ref * ref, axis=1)
    for start in range(0, len(pts), 1024):
        blk = pts[start:start + 1024]
        d2 = np.sum(blk * blk, axis=1)[:, None] + sq_ref[None, :] - 2.0 * blk @ ref.T
        out[start:start + 1024] = np.min(d2, axis=1) <= rad * rad
    return out


def bucket_size(n: int, buckets: Optional[Sequence[int]] = None, minimum: int = 8) -> int:
    """The padded size for ``n`` points: the smallest bucket ``>= n``.

    Default buckets are the powers of two and 1.5 times the powers of two
    from ``minimum`` (8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, ...): at
    most 1.5x padding (the dense ``N x N`` blocks cost at most 2.25x), and
    ``2 log2`` of the size range bounds the number of compiled shapes.

    Raises:
      ValueError: ``n`` exceeds the largest explicit bucket.

    >>> [bucket_size(n) for n in (5, 9, 13, 100, 1000)]
    [8, 12, 16, 128, 1024]
    >>> bucket_size(100, buckets=(64, 256))
    256
    """
    n = validate.count(n, "n")
    if buckets is None:
        size = max(int(minimum), 1 << int(np.ceil(np.log2(n))))
        three_quarters = 3 * size // 4
        return three_quarters if size >= 2 * int(minimum) and three_quarters >= n else size
    if isinstance(buckets, (str, bytes)) or not hasattr(buckets, "__iter__"):
        raise TypeError(f"buckets must be a sequence of positive ints, got {buckets!r}")
    items = list(buckets)
    if not items or not all(isinstance(b, (int, np.integer)) and not isinstance(b, bool)
                            and b >= 1 for b in items):
        raise ValueError(f"buckets must be a non-empty sequence of positive ints, got {items!r}")
    sizes = sorted(int(b) for b in items)
    for b in sizes:
        if b >= n:
            return b
    raise ValueError(f"buckets: a cloud of {n} points exceeds the largest bucket {sizes[-1]}")


def source_bucket_size(n: int, minimum: int = 8) -> int:
    """The finer padded size :func:`tpsn_jax.register` uses for a source cloud.

    Eight buckets per octave, ``2^k + j 2^(k-3)`` (``j = 0..7``; ..., 256, 288,
    320, ..., 480, 512, 576, ...), multiples of 8 below 64: at most 1.125x
    padding from 64 points on (1.06x on average).  Each annealing iteration solves an
    ``(n + d + 1)``-square TPS system, cubic in the source size, and forms
    ``n x m`` correspondences, linear in each; the target keeps
    :func:`bucket_size`'s coarser buckets.  A fixed source (a demonstration
    registered onto a stream of test clouds) compiles once per target bucket
    either way.

    Raises:
      ValueError: ``n`` is not a positive int.
    """
    n, minimum = validate.count(n, "n"), validate.count(minimum, "minimum")
    if n <= minimum:
        return minimum
    octave = 1 << (int(n - 1).bit_length() - 1)  # the power of two below n (n > 1)
    step = max(octave // 8, 8)
    return max(minimum, octave + step * (-(-(n - octave) // step)))


def pad_clouds(clouds, *, size: Optional[int] = None, buckets: Optional[Sequence[int]] = None,
               dtype=np.float32) -> PaddedClouds:
    """Pads clouds of different sizes into one masked batch.

    Args:
      clouds: a sequence of ``(n_i, d)`` clouds of one dimension ``d``.
      size: padded size ``N`` (default: :func:`bucket_size` of the largest);
        ``ValueError`` if a cloud is larger.
      buckets: explicit bucket sizes for the default ``size``.
      dtype: output dtype of the points.

    Returns:
      :class:`PaddedClouds` ``(b, N, d)`` points, ``(b, N)`` mask, ``(b,)`` sizes.
    """
    if isinstance(clouds, np.ndarray) and clouds.ndim == 3:
        clouds = list(clouds)
    if not isinstance(clouds, (list, tuple)) or len(clouds) == 0:
        raise ValueError("clouds must be a non-empty list of (n, d) arrays")
    arrs = [_points_array(c, f"clouds[{i}]") for i, c in enumerate(clouds)]
    d = arrs[0].shape[1]
    for i, a in enumerate(arrs):
        if a.shape[1] != d:
            raise ValueError(f"clouds[{i}] has dimension {a.shape[1]}, clouds[0] has {d}")
    sizes = np.array([len(a) for a in arrs])
    big = int(sizes.max())
    if size is None:
        size = bucket_size(big, buckets)
    elif validate.count(size, "size") < big:
        raise ValueError(f"size must be an int >= the largest cloud ({big}), got {size!r}")
    out = np.empty((len(arrs), int(size), d), dtype)
    mask = np.zeros((len(arrs), int(size)), bool)
    for i, a in enumerate(arrs):
        out[i, :len(a)] = a
        out[i, len(a):] = a[0]
        mask[i, :len(a)] = True
    return PaddedClouds(out, mask, sizes)
