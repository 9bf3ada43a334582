"""The ``tpsn-jax`` command.

``tpsn-jax insertion [--quick] [--out DIR] [--device cpu|gpu] [--backend B]
[--variant V]`` is the main job: the simulated PR2 needle-insertion experiment
of the TPSN paper (Table I and Fig. 5) as a batched hyper-parameter grid search
over the four registration methods, with progress bars; it prints both tables
and writes every output to ``--out``.

``tpsn-jax demo`` registers the shipped demonstration scene (a rope on a table)
onto a perturbed test scene with bidirectional TPS-RPM, prints a summary and
writes a PNG.  ``--data`` takes any ``.npz`` with ``source`` and ``target``
``(n, 3)``/``(m, 3)`` arrays (and optionally ``truth``, the true warped source).

``tpsn-jax register SRC TGT [--method M] [--normals auto|file] --out warp.npz
[--plot warp.png]`` registers two clouds or meshes and saves the warp (clouds
are padded to size buckets, so each bucket compiles once; with
``TPSN_JAX_CACHE=DIR`` the compiled programs persist across calls, see
``_enable_compilation_cache``);
``tpsn-jax warp warp.npz POINTS --out OUT`` applies it to any points, clouds
(normals included) or ``(t, 4, 4)`` poses; ``tpsn-jax toy2d`` compares TPS-RPM
and TPSN-RPM on the paper's 2-D toy shapes.  Bad input exits with status 2 and
a one-line message, any other error with status 1, also in one line
(``TPSN_JAX_DEBUG=1`` shows the traceback instead); output files are written to a
temporary name and renamed, so a failed command leaves nothing partial.
"""

from __future__ import annotations

import argparse
import importlib.resources
import os
import sys
import time

import numpy as np


def default_demo_path():
    """Path of the shipped demo scene (package data)."""
    from tpsn_jax._src.assets import asset_path

    return asset_path("demo_scene.npz")


def _demo(args) -> int:
    import jax

    import tpsn_jax as tj

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    path = args.data or default_demo_path()
    out = _check_out(args.out, "--out", (".png", ".pdf", ".svg", ".jpg")) if args.out else None
    if out:
        _require_extra("plot", ", or --out '' to skip the figure")
    with importlib.resources.as_file(path) if not isinstance(path, str) else _nullctx(path) as p:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"no such file: {p}")
        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [k for k in ("source", "target") if k not in data]
                if missing:
                    raise UserError(f"--data {p} has no {' / '.join(missing)} array")
                source, target = np.asarray(data["source"]), np.asarray(data["target"])
                truth = np.asarray(data["truth"]) if "truth" in data else None
        except UserError:
            raise
        except Exception as err:  # noqa: BLE001 - EOFError, BadZipFile, ValueError, ...
            raise UserError(f"--data {p} is not a readable .npz ({type(err).__name__}: {err})"
                            ) from err
    dt = np.float64 if args.x64 else np.float32
    x, y = source.astype(dt), target.astype(dt)
    kw = dict(n_iter=args.n_iter)
    t0 = time.perf_counter()
    compiled = jax.block_until_ready(tj.tps_rpm_bij(x, y, **kw))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = jax.block_until_ready(tj.tps_rpm_bij(x, y, **kw))
        runs.append(time.perf_counter() - t0)
    warped = np.asarray(res.transform(x))
    print(f"tps_rpm_bij on {len(x)} source / {len(y)} target points ({np.dtype(dt).name}, "
          f"{jax.devices()[0].platform})")
    print(f"  first call (compile + run): {first:.2f} s; run: {np.median(runs) * 1e3:.1f} ms "
          f"(median of {args.repeat})")
    print(f"  cost terms f: {np.asarray(res.cost[:3])}")
    print(f"  cost terms g: {np.asarray(res.cost[3:])}")
    print(f"  final Sinkhorn column error: {float(res.trace.sinkhorn_error[-1]):.3g}")
    if truth is not None:
        before = np.sqrt(np.mean(np.sum((source - truth) ** 2, axis=1)))
        after = np.sqrt(np.mean(np.sum((warped - truth) ** 2, axis=1)))
        print(f"  RMSE to the true warp: before {before * 1e3:.1f} mm, after {after * 1e3:.1f} mm")
    del compiled
    if out:
        from tpsn_jax._src.plot import plot_registration

        with _staged(out) as tmp:
            plot_registration(source, target, res.warp, path=tmp,
                              title=f"tps_rpm_bij: {len(x)} -> {len(y)} points")
        print(f"  figure: {out}")
    return 0


class _nullctx:
    def __init__(self, value):
        self.value = value

    def __enter__(self):
        return self.value

    def __exit__(self, *exc):
        return False


def _enable_compilation_cache():
    """JAX's persistent compilation cache for the CLI.

    On by default on accelerators (folder ``$XDG_CACHE_HOME/tpsn_jax``, i.e.
    ``~/.cache/tpsn_jax``), where one episode program compiles for tens of
    seconds.  On CPU it is off unless ``TPSN_JAX_CACHE`` names a folder: XLA's
    CPU cache loader logs an error about CPU tuning features on every load.
    ``TPSN_JAX_CACHE=""`` turns it off everywhere.  Used by ``insertion``,
    ``erase``, ``register`` and ``warp``: e.g. ``TPSN_JAX_CACHE=~/.cache/tpsn_jax
    tpsn-jax register a.ply b.ply`` pays each size bucket's compile once, not
    once per call.
    """
    import jax

    folder = os.environ.get("TPSN_JAX_CACHE")
    if folder is None:
        if jax.default_backend() == "cpu":
            return
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "tpsn_jax")
    if not folder:
        return
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return  # an unwritable cache folder only costs compile time
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _insertion(args) -> int:
    _require_extra("sim")
    import jax

    if args.device:
        jax.config.update("jax_platforms", "cuda" if args.device == "gpu" else "cpu")
    from tqdm.auto import tqdm

    from tpsn_jax.sim import experiment

    mode = "toy" if args.toy else ("quick" if args.quick else "full")
    label = {"toy": "TOY grid (test size)", "quick": "QUICK mode: reduced grid, 5 offsets, 2 seeds",
             "full": "full grid, 9 offsets, 4 seeds"}[mode]
    print(f"tpsn-jax insertion: {label}; results in {args.out}")
    t0 = time.perf_counter()
    mesh = None
    if args.devices:
        import tpsn_jax as tj

        if args.devices == "all":
            mesh = tj.batch_mesh()
        elif args.devices.isdigit():
            mesh = tj.batch_mesh(int(args.devices))
        else:
            raise ValueError(f"--devices must be a number or 'all', got {args.devices!r}")
        print(f"  batches split over {mesh.shape['batch']} device(s)")
    _enable_compilation_cache()
    from tpsn_jax.sim import insertion

    task = insertion.Task(observe_needle=args.variant == "observe-needle")
    rot_prior = "lfd" if args.variant == "lfd-rot-prior" else "none"
    tables = experiment.run(mode, args.out, progress=tqdm, mesh=mesh, task=task,
                            rot_prior=rot_prior, backend=args.backend, chunk=args.chunk)
    print(f"\nfinished in {time.perf_counter() - t0:.0f} s on {experiment.machine_name()}\n")
    for table in tables.values():
        print(experiment.table_markdown(table))
        print()
    print(f"outputs: {', '.join(sorted(os.listdir(args.out)))}")
    return 0


# ---- erase: the whiteboard-erasing experiment (force-based manipulation) ---------------


def _erase(args) -> int:
    _require_extra("sim")
    from tpsn_jax.sim import erasing_experiment

    mode = "toy" if args.toy else ("quick" if args.quick else "full")
    _enable_compilation_cache()
    print(f"tpsn-jax erase: {mode} mode; results in {args.out}")
    t0 = time.perf_counter()
    summary = erasing_experiment.run_experiment(mode, args.out,
                                                progress=lambda s: print("  " + s))
    print(f"\nfinished in {time.perf_counter() - t0:.0f} s\n")
    print(erasing_experiment.table_markdown(summary))
    print(f"\noutputs: {', '.join(sorted(os.listdir(args.out)))}")
    return 0


def _add_erase_parser(sub) -> None:
    er = sub.add_parser("erase", help="whiteboard erasing with the eraser held higher (MJX)")
    er.add_argument("--quick", action="store_true", help="8 test scenes instead of 24")
    er.add_argument("--out", default="erasing_results", help="output folder")
    er.add_argument("--toy", action="store_true", help=argparse.SUPPRESS)


# ---- end erase --------------------------------------------------------------------------


# ---- force2: rope around a pipe, towel straightening and folding (C MuJoCo) ---------------


def _force2(args) -> int:
    _require_extra("sim")
    from tpsn_jax.sim import rope_pipe, towel

    mode = "toy" if args.toy else ("quick" if args.quick else "full")
    names = ("rope", "towel") if args.task == "both" else (args.task,)
    print(f"tpsn-jax force2: {', '.join(names)}, {mode} mode; results in {args.out}")
    for name in names:
        module = rope_pipe if name == "rope" else towel
        t0 = time.perf_counter()
        summary = module.run_experiment(mode, args.out, progress=lambda s: print("  " + s))
        print(f"\n{name} finished in {time.perf_counter() - t0:.0f} s\n")
        print(module.table_markdown(summary))
    print(f"\noutputs: {', '.join(sorted(os.listdir(args.out)))}")
    return 0


def _add_force2_parser(sub) -> None:
    f2 = sub.add_parser("force2", help="rope around a pipe and towel folding with learned "
                                       "variable impedance (C MuJoCo)")
    f2.add_argument("--task", choices=("rope", "towel", "both"), default="both")
    f2.add_argument("--quick", action="store_true", help="one scene per rope length / towel size")
    f2.add_argument("--out", default="force2_results", help="output folder")
    f2.add_argument("--toy", action="store_true", help=argparse.SUPPRESS)


# ---- end force2 -------------------------------------------------------------------------


# ---- register / warp / toy2d commands and user-error handling ---------------------------------
class UserError(Exception):
    """Bad input from the command line: reported as one line, exit status 2."""


USER_ERRORS = (UserError, ValueError, TypeError, OSError, KeyError, EOFError, MemoryError)
# OSError: FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, a full
# disk.  Anything else is reported as an internal error (exit 1), also without a traceback.


# the optional dependency groups (pyproject.toml) and the modules each one provides
_EXTRAS = {"sim": ("mujoco", "mujoco.mjx", "matplotlib"), "plot": ("matplotlib",)}


def _require_extra(extra: str, hint: str = "") -> None:
    """Checks that an optional dependency group is installed, before any work.

    For ``sim`` it first imports :mod:`tpsn_jax.sim`, which sets the CPU flag MJX
    needs while jax has not run anything yet.  A missing module becomes a
    one-line :class:`UserError` naming the ``pip install`` that adds the group.
    """
    import importlib
    import importlib.util

    missing = []
    for module in _EXTRAS[extra]:
        try:
            if extra == "sim" and module == "mujoco":
                importlib.import_module("tpsn_jax.sim")
                importlib.import_module("mujoco")
            elif importlib.util.find_spec(module) is None:
                missing.append(module)
        except ImportError as err:
            missing.append(err.name or module)
    if missing:
        raise UserError(f"this needs the optional '{extra}' dependencies (not installed: "
                        f"{', '.join(dict.fromkeys(missing))}): pip install \"tpsn_jax[{extra}]\" "
                        f"(in a checkout: pip install -e \".[{extra}]\"){hint}")


def _check_out(path, flag: str, suffixes=None) -> str:
    """Checks an output file path before any work: not empty, not a folder, its folder
    exists (and is a folder), and a known suffix.  Returns the path."""
    if not path or not str(path).strip():
        raise UserError(f"{flag} is empty: give a file name")
    path = os.fspath(path)
    if os.path.isdir(path) or path.endswith(os.sep):
        raise UserError(f"{flag} {path} is a folder: give a file name inside it")
    folder = os.path.dirname(os.path.abspath(path))
    probe = folder
    while probe and not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if probe and not os.path.isdir(probe):
        raise UserError(f"{flag} {path}: {probe} is a file, not a folder")
    if not os.path.isdir(folder):
        raise UserError(f"{flag} {path}: the folder {folder} does not exist")
    if suffixes is not None and os.path.splitext(path)[1].lower() not in suffixes:
        raise UserError(f"{flag} {path} must end with one of {', '.join(suffixes)}")
    return path


def _check_out_folder(path, flag: str) -> str:
    """Checks an output folder: not empty, not a regular file, no file above it."""
    if not path or not str(path).strip():
        raise UserError(f"{flag} is empty: give a folder")
    probe = os.path.abspath(path)
    while probe and not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if probe and not os.path.isdir(probe):
        raise UserError(f"{flag} {path}: {probe} is a file, not a folder")
    return path


class _staged:
    """``with _staged(path) as tmp:`` write ``tmp`` (same folder and suffix), renamed to
    ``path`` only when the block succeeds; on failure the temporary file is removed."""

    def __init__(self, path):
        self.path = os.fspath(path)

    def __enter__(self):
        import tempfile

        folder = os.path.dirname(os.path.abspath(self.path))
        base, suffix = os.path.splitext(os.path.basename(self.path))
        fd, self.tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=suffix, dir=folder)
        os.close(fd)
        return self.tmp

    def __exit__(self, kind, value, tb):
        if kind is None:
            os.replace(self.tmp, self.path)
        elif os.path.exists(self.tmp):
            os.remove(self.tmp)
        return False


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _positive_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def sample_path(name: str) -> str:
    """Path (a string) of a shipped sample file (``sample_source.ply``, ...).

    A source checkout's own ``assets/`` comes first, then the installed package data.
    """
    import pathlib

    from tpsn_jax._src.assets import asset_path

    local = pathlib.Path(__file__).resolve().parents[1] / "assets" / name
    return str(local) if local.is_file() else str(asset_path(name))


def _progress(total, desc):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False, disable=not sys.stderr.isatty())


def _register(args) -> int:
    _enable_compilation_cache()
    import tpsn_jax as tj
    from tpsn_jax import clouds

    method = args.method
    needs_normals = method in ("tpsn", "tpsn-rpm", "tps-rpm-then-tpsn", "tps-rpma")
    _check_out(args.out, "--out")  # a folder named without .npz is refused, not extended
    out_path = _check_out(args.out if args.out.lower().endswith(".npz")
                          else args.out + ".npz", "--out", (".npz",))
    plot_path = (_check_out(args.plot, "--plot", (".png", ".pdf", ".svg", ".jpg"))
                 if args.plot is not None else None)
    if plot_path is not None:
        _require_extra("plot")
    if plot_path is not None and os.path.abspath(plot_path) == os.path.abspath(out_path):
        raise UserError("--plot and --out name the same file")
    bar = _progress(4, "register")
    src = clouds.load_cloud(args.source, n_points=args.n_points, seed=0)
    tgt = clouds.load_cloud(args.target, n_points=args.n_points, seed=1)
    if args.voxel:
        src = clouds.voxel_downsample(src.points, args.voxel, normals=src.normals) \
            if src.normals is not None else tj.Cloud.create(clouds.voxel_downsample(src.points, args.voxel))
        tgt = clouds.voxel_downsample(tgt.points, args.voxel, normals=tgt.normals) \
            if tgt.normals is not None else tj.Cloud.create(clouds.voxel_downsample(tgt.points, args.voxel))
    bar.update()
    kw, normals = {}, {}
    if needs_normals:
        for side, cloud in (("source", src), ("target", tgt)):
            if args.normals == "file":
                if cloud.normals is None:
                    raise UserError(f"--normals file: {getattr(args, side)} has no normals "
                                    "(use --normals auto)")
                normals[side] = np.asarray(cloud.normals, np.float32)
            else:
                auto, ambiguous = clouds.with_normals(np.asarray(cloud.points, np.float32),
                                                      return_ambiguous=True)
                normals[side] = np.asarray(auto.normals, np.float32)
                if ambiguous.any() and method in ("tpsn-rpm", "tps-rpm-then-tpsn"):
                    kw["sign_invariant"] = True  # PCA could not decide some signs
    elif args.normals == "file":
        raise UserError(f"--normals only applies to the normal methods, not {method}")
    bar.update()
    if args.n_iter is not None and method not in ("tps", "tpsn"):
        kw["n_iter"] = args.n_iter
    x, y = src.points.astype(np.float32), tgt.points.astype(np.float32)
    if method in ("tps", "tpsn") and len(x) != len(y):
        raise UserError(f"--method {method} needs corresponding points: {len(x)} source vs "
                        f"{len(y)} target points")
    if needs_normals:  # normals at the points ("tpsn": the target normal of each source normal)
        x = tj.Cloud.create(x, normals["source"])
        y = tj.Cloud.create(y, normals["target"])
    t0 = time.perf_counter()
    reg = tj.register(x, y, method=method, normalize=not args.no_normalize, **kw)
    x, y = np.asarray(x.points if needs_normals else x), np.asarray(
        y.points if needs_normals else y)
    warped = np.asarray(reg.transform(x))
    elapsed = time.perf_counter() - t0
    if not np.all(np.isfinite(warped)):  # never write a warp that produces NaN
        raise UserError("the registration produced non-finite points; check the inputs' values "
                        "and units")
    bar.update()
    with _staged(out_path) as tmp_npz:  # both outputs appear together, or neither
        reg.save(tmp_npz)
        if plot_path is not None:
            import tpsn_jax.plot as tp

            with _staged(plot_path) as tmp_png:
                if x.shape[1] == 2:
                    tp.plot_warp_2d(x, y, reg.warp, correspondence=reg.correspondence,
                                    path=tmp_png)
                else:
                    tp.plot_registration(x, y, reg.warp, path=tmp_png, title=f"{method}")
    bar.update()
    bar.close()
    d2 = np.sum((warped[:, None, :] - y[None, :, :]) ** 2, axis=-1)
    chamfer = 0.5 * (np.mean(np.sqrt(d2.min(axis=1))) + np.mean(np.sqrt(d2.min(axis=0))))
    print(f"{method}: {len(x)} source -> {len(y)} target points in {elapsed:.2f} s "
          f"(compile included)")
    print(f"  mean nearest-neighbour distance after warping: {chamfer:.4g} (file units)")
    print(f"  warp: {out_path}")
    if plot_path is not None:
        print(f"  figure: {plot_path}")
    return 0


def _warp(args) -> int:
    import os as _os

    import tpsn_jax as tj
    from tpsn_jax import clouds

    if not _os.path.isfile(args.warp):
        raise FileNotFoundError(f"no such file: {args.warp}")
    out_path = _check_out(args.out, "--out", (".npy", ".npz", ".xyz", ".txt", ".pts", ".csv",
                                              ".ply"))
    _enable_compilation_cache()
    try:
        reg = tj.Registration.load(args.warp)
    except (OSError, KeyError) as err:
        raise UserError(f"{args.warp} is not a saved registration ({err})") from err
    if reg.batch_shape:
        raise UserError(f"{args.warp} holds a batch of {reg.batch_shape} registrations; "
                        "save one of them (reg[i].save) to apply it")
    suffix = _os.path.splitext(args.points)[1].lower()
    poses = None
    if suffix == ".npy":
        if not _os.path.isfile(args.points):
            raise FileNotFoundError(f"no such file: {args.points}")
        try:
            head = np.load(args.points, allow_pickle=False, mmap_mode="r")
        except Exception as err:  # noqa: BLE001 - EOFError, ValueError, ...
            raise UserError(f"{args.points} is not a readable .npy ({type(err).__name__}: "
                            f"{err})") from err
        if head.ndim == 3:  # (t, d+1, d+1) poses
            if head.dtype.kind not in "biuf":
                raise UserError(f"{args.points} holds {head.dtype} values, not real poses")
            poses = np.array(head)
    if poses is not None:
        if not out_path.lower().endswith(".npy"):
            raise UserError("poses (a (t, 4, 4) .npy) are written to a .npy --out")
        if poses.shape[-1] != reg.dim + 1:
            raise UserError(f"{args.points} holds {poses.shape[-2]}x{poses.shape[-1]} poses, "
                            f"the warp is {reg.dim}-D ({reg.dim + 1}x{reg.dim + 1} poses)")
        out = np.asarray(reg.transform_poses(poses.astype(np.float32)))
        if not np.all(np.isfinite(out)):
            raise UserError("the warped poses are not finite; nothing written")
        with _staged(out_path) as tmp:
            np.save(tmp, out)
        print(f"warped {len(poses)} poses -> {out_path}")
        return 0
    cloud = clouds.load_cloud(args.points)
    pts = cloud.points.astype(np.float32)
    if pts.shape[1] != reg.dim:
        raise UserError(f"{args.points} has {pts.shape[1]}-D points, the warp is {reg.dim}-D")
    warped = np.asarray(reg.transform(pts), float)
    nrm = None
    if cloud.normals is not None:
        nrm = np.asarray(reg.transform_normals(pts, cloud.normals.astype(np.float32)), float)
    if not np.all(np.isfinite(warped)) or (nrm is not None and not np.all(np.isfinite(nrm))):
        raise UserError("the warped points are not finite; nothing written")
    clouds.save_cloud(out_path, warped, nrm)  # atomic
    print(f"warped {len(pts)} points{' and normals' if nrm is not None else ''} -> {out_path}")
    return 0


def _toy2d(args) -> int:
    _require_extra("plot")
    import tpsn_jax as tj
    import tpsn_jax.plot as tp
    from tpsn_jax._src import toys

    out_path = _check_out(args.out, "--out", (".png", ".pdf", ".svg", ".jpg"))
    scenes = toys.fig2_scenes()
    names = list(scenes) if args.scene == "all" else [args.scene]
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(names), 2, figsize=(10, 5 * len(names)), squeeze=False)
    from tqdm.auto import tqdm

    for row, name in enumerate(tqdm(names, desc="toy2d", disable=not sys.stderr.isatty())):
        src, tgt = scenes[name]
        f32 = lambda a: np.asarray(a, np.float32)
        x, y = f32(src.points), f32(tgt.points)
        common = dict(n_iter=args.n_iter, temp_init=1e-2, bend_init=0.1, temp_final=1e-4,
                      bend_final=1e-4)
        runs = {
            "TPS-RPM": tj.register(x, y, method="tps-rpm", **common),
            "TPSN-RPM": tj.register(tj.Cloud.create(x, f32(src.normals), sites=f32(src.sites)),
                                    tj.Cloud.create(y, f32(tgt.normals), sites=f32(tgt.sites)),
                                    method="tpsn-rpm", beta_final=0.1, beta_init=1e-3, **common),
        }
        for col, (label, reg) in enumerate(runs.items()):
            err = np.linalg.norm(np.asarray(reg.transform(f32(src.corners))) - tgt.corners, axis=1)
            # normal error: warped source normal vs the normal of the nearest target site
            ws = np.asarray(reg.transform(f32(src.sites)))
            wu = np.asarray(reg.transform_normals(f32(src.sites), f32(src.normals)))
            near = np.argmin(np.sum((ws[:, None] - tgt.sites[None]) ** 2, axis=-1), axis=1)
            ang = np.degrees(np.arccos(np.clip(np.sum(wu * tgt.normals[near], axis=1), -1, 1)))
            print(f"{name:14s} {label:9s} corner error {np.mean(err) * 100:.2f} units "
                  f"(1 unit = 1 cm), normal error {np.mean(ang):.1f} deg, "
                  f"total cost {float(reg.total_cost):.3g}")
            tp.plot_warp_2d(x, y, reg.warp, source_sites=src.sites, source_normals=src.normals,
                            target_sites=tgt.sites, target_normals=tgt.normals,
                            ax=axes[row, col], title=f"{name}: {label}")
    fig.tight_layout()
    with _staged(out_path) as tmp:
        fig.savefig(tmp, dpi=100)
    print(f"figure: {out_path}")
    return 0


def add_ux_commands(sub) -> None:
    """Adds ``register``, ``warp`` and ``toy2d`` to the subparsers."""
    from tpsn_jax._src.register import METHODS

    reg = sub.add_parser("register", help="register a source cloud/mesh onto a target; save the warp",
                         description="Register SRC onto TGT (.ply/.obj/.stl/.off meshes, .npy, "
                         ".npz, .xyz text) and save the warp to an .npz that `tpsn-jax warp` "
                         "applies to any points.")
    reg.add_argument("source", help="source (demonstration) cloud or mesh")
    reg.add_argument("target", help="target (test) cloud or mesh")
    reg.add_argument("--method", choices=METHODS, default="auto",
                     help="registration method (auto: the robust default of tj.register)")
    reg.add_argument("--normals", choices=("auto", "file"), default="auto",
                     help="normals for the normal methods: PCA estimates or the file's own")
    reg.add_argument("--n-points", type=_positive_int, default=None,
                     help="sample this many surface points from meshes (default: vertices)")
    reg.add_argument("--voxel", type=_positive_float, default=None, help="voxel-downsample first (file units)")
    reg.add_argument("--normalize", action="store_true",
                     help="register in the unit box (the default; kept for old scripts)")
    reg.add_argument("--no-normalize", action="store_true",
                     help="run the method in the files' units (lfd's defaults assume metres)")
    reg.add_argument("--n-iter", type=_positive_int, default=None, help="annealing iterations")
    reg.add_argument("--out", default="warp.npz", help="warp file to write (.npz)")
    reg.add_argument("--plot", default=None, help="PNG figure to write (optional)")
    warp = sub.add_parser("warp", help="apply a saved warp to points, a cloud or poses",
                          description="Apply a warp saved by `tpsn-jax register` to POINTS (any "
                          "cloud format; normals are warped too; a (t, 4, 4) .npy is read as "
                          "poses).")
    warp.add_argument("warp", help="warp .npz written by `tpsn-jax register`")
    warp.add_argument("points", help="points / cloud / mesh / (t, 4, 4) poses .npy")
    warp.add_argument("--out", required=True, help="output file (.npy, .npz, .xyz, .txt, .ply)")
    toy = sub.add_parser("toy2d", help="TPS-RPM vs TPSN-RPM on the paper's 2-D toy shapes (Fig. 2)",
                         description="TPS-RPM vs TPSN-RPM on the paper's Fig. 2 shapes with one "
                         "fixed setting each (the grid-searched reproduction is "
                         "benchmarks/fig2_toys.py); prints corner and normal errors and writes "
                         "a figure.")
    toy.add_argument("--scene", choices=("vase", "square_circle", "all"), default="all")
    toy.add_argument("--n-iter", type=_positive_int, default=20, help="annealing iterations")
    toy.add_argument("--out", default="toy2d.png", help="PNG figure to write")


UX_COMMANDS = {"register": _register, "warp": _warp, "toy2d": _toy2d}


def _run_reporting_user_errors(fn, args) -> int:
    """Runs a command; bad input becomes ``tpsn-jax: error: ...`` on stderr and exit status 2.

    Set ``TPSN_JAX_DEBUG=1`` to get the traceback instead.  Anything else (a bug) is
    reported as ``tpsn-jax CMD: internal error (Type): ...`` with exit status 1, also
    without a traceback unless ``TPSN_JAX_DEBUG=1``.
    """
    debug = os.environ.get("TPSN_JAX_DEBUG") not in (None, "", "0")
    try:
        if args.command in ("insertion", "erase", "force2"):  # folder outputs
            _check_out_folder(args.out, "--out")
        return fn(args)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"tpsn-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the one place every error is reported
        if debug:
            raise
        import zipfile

        text = str(err).strip()
        msg = text.splitlines()[0] if text else type(err).__name__
        if isinstance(err, KeyError):
            msg = f"missing key {msg}"
        elif isinstance(err, (EOFError, MemoryError, zipfile.BadZipFile)) and text:
            msg = f"{type(err).__name__}: {msg}" if type(err).__name__ not in msg else msg
        user = isinstance(err, USER_ERRORS + (zipfile.BadZipFile,))
        kind = "error" if user else f"internal error ({type(err).__name__})"
        hint = "" if user else " (set TPSN_JAX_DEBUG=1 for the traceback)"
        print(f"tpsn-jax {args.command}: {kind}: {msg}{hint}", file=sys.stderr)
        return 2 if user else 1
# ---- end register / warp / toy2d ----------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with the project's rule for bad input: one line on stderr and exit status 2
    (no usage block; ``--help`` still prints it).  Subcommand parsers inherit the class."""

    def error(self, message):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def main(argv=None) -> int:
    parser = _Parser(prog="tpsn-jax", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="register the shipped demo scene and plot it")
    demo.add_argument("--data", help=".npz with 'source' and 'target' (default: shipped scene)")
    demo.add_argument("--out", default="tpsn_demo.png", help="PNG to write ('' to skip)")
    demo.add_argument("--n-iter", type=_positive_int, default=20, help="annealing iterations")
    demo.add_argument("--repeat", type=_positive_int, default=5, help="timed repetitions (>= 1)")
    demo.add_argument("--x64", action="store_true", help="compute in float64")
    ins = sub.add_parser("insertion", help="the PR2 needle-insertion grid search (Table I, Fig. 5)")
    ins.add_argument("--quick", action="store_true",
                     help="reduced grid and offsets (about a minute on 2 CPU cores)")
    ins.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="auto",
                     help="physics: MuJoCo's threaded C simulator, MJX, or auto (MJX on an "
                          "accelerator, C MuJoCo on CPU)")
    ins.add_argument("--chunk", type=_positive_int, default=None,
                     help="episodes per compiled physics call (default: 256 on C MuJoCo, 512 "
                          "on MJX on CPU, 2048 on MJX on a GPU)")
    ins.add_argument("--variant", choices=("paper", "observe-needle", "lfd-rot-prior"),
                     default="paper", help="scene/prior variant of the protocol (default: the "
                                           "paper's observation, no rotation prior)")
    ins.add_argument("--out", default="insertion_results", help="output folder")
    ins.add_argument("--device", choices=("cpu", "gpu"), default=None,
                     help="JAX platform (default: JAX's choice)")
    ins.add_argument("--toy", action="store_true", help=argparse.SUPPRESS)
    ins.add_argument("--devices", default=None,
                     help="split every batch of episodes over this many local devices "
                          "('all' for every one; default: one device)")
    _add_erase_parser(sub)
    _add_force2_parser(sub)
    add_ux_commands(sub)
    args = parser.parse_args(argv)
    commands = dict(UX_COMMANDS, demo=_demo, insertion=_insertion, erase=_erase,
                    force2=_force2)
    if args.command in commands:
        return _run_reporting_user_errors(commands[args.command], args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
