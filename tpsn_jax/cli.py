"""The ``tpsn-jax`` command.

``tpsn-jax insertion [--quick] [--out DIR] [--device cpu|gpu]`` is the main job:
the simulated PR2 needle-insertion experiment of the TPSN paper (Table I and
Fig. 5) as a batched hyper-parameter grid search over the four registration
methods, with progress bars; it prints both tables and writes every output to
``--out``.

``tpsn-jax demo`` registers the shipped demonstration scene (a rope on a table)
onto a perturbed test scene with bidirectional TPS-RPM, prints a summary and
writes a PNG.  ``--data`` takes any ``.npz`` with ``source`` and ``target``
``(n, 3)``/``(m, 3)`` arrays (and optionally ``truth``, the true warped source).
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
    with importlib.resources.as_file(path) if not isinstance(path, str) else _nullctx(path) as p:
        data = np.load(p)
        source, target = np.asarray(data["source"]), np.asarray(data["target"])
        truth = np.asarray(data["truth"]) if "truth" in data else None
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
    warped = np.asarray(res.f(x))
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
    if args.out:
        from tpsn_jax._src.plot import plot_registration

        plot_registration(source, target, res.f, path=args.out,
                          title=f"tps_rpm_bij: {len(x)} -> {len(y)} points")
        print(f"  figure: {args.out}")
    return 0


class _nullctx:
    def __init__(self, value):
        self.value = value

    def __enter__(self):
        return self.value

    def __exit__(self, *exc):
        return False


def _insertion(args) -> int:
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
    tables = experiment.run(mode, args.out, progress=tqdm)
    print(f"\nfinished in {time.perf_counter() - t0:.0f} s on {experiment.machine_name()}\n")
    for table in tables.values():
        print(experiment.table_markdown(table))
        print()
    print(f"outputs: {', '.join(sorted(os.listdir(args.out)))}")
    return 0


# ---- erase: the whiteboard-erasing experiment (force-based manipulation) ---------------


def _erase(args) -> int:
    from tpsn_jax.sim import erasing

    mode = "toy" if args.toy else ("quick" if args.quick else "full")
    print(f"tpsn-jax erase: {mode} mode; results in {args.out}")
    t0 = time.perf_counter()
    summary = erasing.run_experiment(mode, args.out, progress=lambda s: print("  " + s))
    print(f"\nfinished in {time.perf_counter() - t0:.0f} s\n")
    print(erasing.table_markdown(summary))
    print(f"\noutputs: {', '.join(sorted(os.listdir(args.out)))}")
    return 0


def _add_erase_parser(sub) -> None:
    er = sub.add_parser("erase", help="whiteboard erasing with the eraser held higher (MJX)")
    er.add_argument("--quick", action="store_true", help="8 test scenes instead of 24")
    er.add_argument("--out", default="erasing_results", help="output folder")
    er.add_argument("--toy", action="store_true", help=argparse.SUPPRESS)


# ---- end erase --------------------------------------------------------------------------


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tpsn-jax", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="register the shipped demo scene and plot it")
    demo.add_argument("--data", help=".npz with 'source' and 'target' (default: shipped scene)")
    demo.add_argument("--out", default="tpsn_demo.png", help="PNG to write ('' to skip)")
    demo.add_argument("--n-iter", type=int, default=20, help="annealing iterations")
    demo.add_argument("--repeat", type=int, default=5, help="timed repetitions")
    demo.add_argument("--x64", action="store_true", help="compute in float64")
    ins = sub.add_parser("insertion", help="the PR2 needle-insertion grid search (Table I, Fig. 5)")
    ins.add_argument("--quick", action="store_true",
                     help="reduced grid and offsets (under 10 minutes on 2 CPU cores)")
    ins.add_argument("--out", default="insertion_results", help="output folder")
    ins.add_argument("--device", choices=("cpu", "gpu"), default=None,
                     help="JAX platform (default: JAX's choice)")
    ins.add_argument("--toy", action="store_true", help=argparse.SUPPRESS)
    _add_erase_parser(sub)  # erase
    args = parser.parse_args(argv)
    if args.command == "demo":
        return _demo(args)
    if args.command == "insertion":
        return _insertion(args)
    if args.command == "erase":  # erase
        return _erase(args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
