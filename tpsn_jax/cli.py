"""The ``tpsn-jax`` command.

``tpsn-jax demo`` registers the shipped demonstration scene (a rope on a table)
onto a perturbed test scene with bidirectional TPS-RPM, prints a summary and
writes a PNG.  ``--data`` takes any ``.npz`` with ``source`` and ``target``
``(n, 3)``/``(m, 3)`` arrays (and optionally ``truth``, the true warped source).
"""

from __future__ import annotations

import argparse
import importlib.resources
import sys
import time

import numpy as np


def default_demo_path():
    """Path of the shipped demo scene (package data)."""
    return importlib.resources.files("tpsn_jax.assets").joinpath("demo_scene.npz")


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tpsn-jax", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="register the shipped demo scene and plot it")
    demo.add_argument("--data", help=".npz with 'source' and 'target' (default: shipped scene)")
    demo.add_argument("--out", default="tpsn_demo.png", help="PNG to write ('' to skip)")
    demo.add_argument("--n-iter", type=int, default=20, help="annealing iterations")
    demo.add_argument("--repeat", type=int, default=5, help="timed repetitions")
    demo.add_argument("--x64", action="store_true", help="compute in float64")
    args = parser.parse_args(argv)
    if args.command == "demo":
        return _demo(args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
