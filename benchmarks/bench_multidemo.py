"""Time of one trajectory-aware registration call, K = 5 demonstrations, beside the single demo
and the ablation on the same scene (float32, after compilation).

Scenes: a clean towel (135 points a cloud, T = 50) and a clean box (258 points, T = 60) of
``tpsn_jax.datasets``.  Each method is compiled once (``lower().compile()``, timed apart) and
run ``--repeat`` times on the same scene; the table gives the median and the ratio to the
single demo measured in the same run.

Usage: ``python benchmarks/bench_multidemo.py [--repeat 5] [--out benchmarks/results/multidemo3/time_cpu.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

import tpsn_jax as tj
from tpsn_jax import datasets as scenes

HERE = os.path.dirname(os.path.abspath(__file__))


def _scene(task):
    gen = scenes.towel_fold_task if task == "towel" else scenes.box_pick_task
    p = gen(n_demos=5, n_tests=1, seed=1)
    f32 = lambda a: np.asarray(a, np.float32)
    return (f32(p["demo_clouds"]), p["demo_masks"], f32(p["demo_trajectories"]),
            f32(p["test_clouds"][0]), p["test_masks"][0])


def time_method(args, mode, repeat, **kw):
    fn = jax.jit(lambda dc, dm, dq, tc, tm: tj.trajectory_aware_registration(
        dc, dq, tc, demo_cloud_masks=dm, test_mask=tm, mode=mode, **kw).mean_trajectory)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return dict(compile_s=compile_s, median_s=float(np.median(runs)), min_s=float(np.min(runs)),
                max_s=float(np.max(runs)))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "multidemo3",
                                                      f"time_{jax.default_backend()}.json"))
    args = parser.parse_args()
    if args.repeat < 1:
        raise SystemExit("bench_multidemo: --repeat must be >= 1")
    rows = []
    for task in ("towel", "box"):
        scene = _scene(task)
        n = int(scene[1].sum(axis=1).max())
        base = None
        for label, mode, kw in (("single_demo", "single_demo", {}),
                                ("ablated (multistart)", "ablated", {}),
                                ("trajectory_aware (multistart, default)", "trajectory_aware", {}),
                                ("trajectory_aware (gradient_affine, round 2)",
                                 "trajectory_aware", dict(solver="gradient_affine",
                                                          bandwidth_init=0.1, n_steps=400,
                                                          var_coef=0.1))):
            r = time_method(scene, mode, args.repeat, **kw)
            base = r["median_s"] if base is None else base
            rows.append(dict(task=task, points=n, method=label, ratio_to_single=r["median_s"] / base,
                             **r))
            print(f"{task:5s} n={n:3d} {label:45s} compile {r['compile_s']:6.1f} s  "
                  f"run {r['median_s'] * 1e3:8.1f} ms (x{rows[-1]['ratio_to_single']:.1f})",
                  flush=True)
    load = os.getloadavg()
    dev = jax.devices()[0]
    result = dict(machine=dict(platform=dev.platform, device_kind=dev.device_kind,
                               cpu=platform.machine(), cpu_count=os.cpu_count(),
                               jax=jax.__version__, load_average=list(load)),
                  repeat=args.repeat, rows=rows)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(tmp, args.out)
    print("| task | points | method | compile s | run ms (median) | x single demo |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['points']} | {r['method']} | {r['compile_s']:.1f} | "
              f"{r['median_s'] * 1e3:.0f} | {r['ratio_to_single']:.1f} |")
    print(f"load average during the run: {load[0]:.1f} (1 min), machine {result['machine']}")


if __name__ == "__main__":
    main()
