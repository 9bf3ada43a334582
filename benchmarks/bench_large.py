"""Beyond the dense limit: farthest-point subsets registered, the full cloud warped.

For source clouds of ``--sizes`` points (the benchmark scene of ``benchmarks/run.py``: a
smooth known warp, 10 % missing points, 10 % outliers), registers farthest-point subsets of
``--max-points`` points with ``tj.tps_rpm_bij(x, y, max_points=k)`` and reports the time and
the RMSE of the *full* warped source against the known warp; the dense ``tps_rpm_bij`` runs
next to it where it fits in ``--dense-up-to`` points. Prints a table and writes JSON.

Usage: ``python benchmarks/bench_large.py [--sizes 1000,5000,10000] [--max-points 250,500,1000]``
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import tpsn_jax as tj  # noqa: E402
import jax  # noqa: E402
from tpsn_jax import datasets as synthetic  # noqa: E402


def scene(n, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.3, size=(n, 3)) + np.array([0.5, -0.15, 0.7])
    y, _, truth = synthetic.perturbed_copy(x, outlier_frac=0.1, missing_frac=0.1, seed=seed)
    return x.astype(np.float32), y.astype(np.float32), truth


def rmse(a, b):
    return float(np.sqrt(np.mean(np.sum((np.asarray(a, float) - b) ** 2, axis=1))))


def timed(fn, repeat):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return out, first, float(np.median(times)) if times else first


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="1000,5000,10000")
    parser.add_argument("--max-points", default="250,500,1000")
    parser.add_argument("--dense-up-to", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    dev = jax.devices()[0]
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        x, y, truth = scene(n)
        base = dict(n=n, m=len(y), rmse_before_mm=1e3 * rmse(x, truth))
        if n <= args.dense_up_to:
            res, first, med = timed(lambda: tj.tps_rpm_bij(x, y), args.repeat)
            rows.append(dict(base, variant="dense tps_rpm_bij", points=n, first_call_s=first,
                             run_s=med, rmse_mm=1e3 * rmse(res.transform(x), truth)))
        for k in [int(s) for s in args.max_points.split(",")]:
            if k >= n:
                continue
            t0 = time.perf_counter()
            sub = tj.tps_rpm_bij(x, y, max_points=k)
            jax.block_until_ready(sub.warp.w_nd)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            sub = tj.tps_rpm_bij(x, y, max_points=k)
            warped = np.asarray(jax.block_until_ready(sub.transform(x)))
            run = time.perf_counter() - t0
            rows.append(dict(base, variant="farthest-point subsets", points=k, first_call_s=first,
                             run_s=run, rmse_mm=1e3 * rmse(warped, truth)))
        for r in rows[-3:]:
            if r["n"] == n:
                print(f"N={n:>6} {r['variant']:>24} {r['points']:>5} pts: run {r['run_s']:.2f} s "
                      f"(first {r['first_call_s']:.2f} s), RMSE {r['rmse_mm']:.1f} mm "
                      f"(before {r['rmse_before_mm']:.1f} mm)")
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                   f"large_{dev.platform}.json")
    with open(out, "w") as fh:
        json.dump(dict(device=f"{dev.platform}: {dev.device_kind}", jax=jax.__version__,
                       date=time.strftime("%Y-%m-%d"), rows=rows), fh, indent=1)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
