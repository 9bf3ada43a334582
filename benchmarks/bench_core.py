"""Core registration benchmark: compile and run time of bidirectional TPS-RPM,
batched throughput, float32/float64 agreement, and the same algorithm in plain
NumPy/SciPy float64 (the reference's conventions, ``tests/reference.py``) side by
side in the same run.

Usage: ``python benchmarks/bench_core.py [--quick] [--out benchmarks/results/core_<platform>.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import tpsn_jax as tj  # noqa: E402
from tpsn_jax import datasets as synthetic  # noqa: E402


def _median_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.min(times))


def _scene(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.3, size=(n, 3)) + [0.5, -0.15, 0.7]
    y, _, truth = synthetic.perturbed_copy(x, outlier_frac=0.1, missing_frac=0.1, seed=seed)
    return x, y, truth


def bench_single(n, dtype, repeat):
    x, y, _ = _scene(n, 0)
    x, y = x.astype(dtype), y.astype(dtype)
    fn = jax.jit(lambda a, b: tj.tps_rpm_bij(a, b))
    t0 = time.perf_counter()
    lowered = fn.lower(x, y)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(x, y))
    med, best = _median_time(lambda: compiled(x, y), repeat)
    return dict(n=n, m=len(y), dtype=np.dtype(dtype).name, trace_s=t1 - t0, compile_s=t2 - t1,
                run_median_s=med, run_min_s=best)


def bench_batch(n, batch, repeat):
    scenes = [_scene(n, s) for s in range(batch)]
    m_max = max(len(s[1]) for s in scenes)
    x_b = np.stack([s[0] for s in scenes]).astype(np.float32)
    y_b = np.zeros((batch, m_max, 3), np.float32)
    ym_b = np.zeros((batch, m_max), bool)
    for i, s in enumerate(scenes):
        y_b[i, : len(s[1])] = s[1]
        ym_b[i, : len(s[1])] = True
    sources, targets = tj.Cloud.create(x_b), tj.Cloud.create(y_b, mask=ym_b)
    fn = jax.jit(jax.vmap(lambda a, b: tj.tps_rpm_bij(a, b).total_cost))
    t0 = time.perf_counter()
    compiled = fn.lower(sources, targets).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(sources, targets))
    med, best = _median_time(lambda: compiled(sources, targets), repeat)
    return dict(n=n, batch=batch, compile_s=compile_s, run_median_s=med,
                registrations_per_s=batch / med)


def bench_reference(n, repeat):
    import reference

    x, y, _ = _scene(n, 0)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        reference.tps_rpm_reference(x, y, bidirectional=True)
        times.append(time.perf_counter() - t0)
    return dict(n=n, run_median_s=float(np.median(times)))


def agreement(seeds):
    """max |f32 warp - f64 warp| / cloud extent over several scenes."""
    out = []
    for s in seeds:
        x, y, _ = _scene(150, s)
        w32 = np.asarray(tj.tps_rpm_bij(x.astype(np.float32), y.astype(np.float32)).transform(
            x.astype(np.float32)))
        with jax.enable_x64(True):
            w64 = np.asarray(tj.tps_rpm_bij(x, y).transform(jnp.asarray(x)))
        out.append(float(np.max(np.abs(w32 - w64)) / np.max(x.max(0) - x.min(0))))
    return out


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--batches", default=None, help="comma-separated batch sizes")
    args = parser.parse_args()
    repeat = 3 if args.quick else 10
    device = jax.devices()[0]
    info = dict(platform=device.platform, device=str(device.device_kind),
                cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
                jax=jax.__version__)
    single = [bench_single(150, np.float32, repeat)]
    with jax.enable_x64(True):
        single.append(bench_single(150, np.float64, repeat))
    ref = bench_reference(150, 3 if args.quick else 5)
    sizes = ((4,) if args.quick else (1, 4, 16)) if args.batches is None else tuple(
        int(b) for b in args.batches.split(","))
    batches = [bench_batch(150, b, max(2, repeat // 3)) for b in sizes]
    agree = agreement(range(2 if args.quick else 5))
    result = dict(info=info, single=single, numpy_reference=ref, batched=batches,
                  f32_vs_f64_rel=agree)

    print(f"device: {info['platform']} ({info['device']}), {info['cores']} cores, jax {info['jax']}")
    print("\n| tps_rpm_bij N=150 | trace s | compile s | run ms (median) | speed-up vs NumPy f64 |")
    print("|---|---|---|---|---|")
    for row in single:
        print(f"| tpsn_jax {row['dtype']} | {row['trace_s']:.2f} | {row['compile_s']:.2f} | "
              f"{row['run_median_s'] * 1e3:.1f} | {ref['run_median_s'] / row['run_median_s']:.1f}x |")
    print(f"| NumPy/SciPy float64 (reference conventions) | - | - | {ref['run_median_s'] * 1e3:.1f} | 1.0x |")
    print("\n| batched (vmap) N=150 | compile s | run ms | registrations/s |")
    print("|---|---|---|---|")
    for row in batches:
        print(f"| B={row['batch']} | {row['compile_s']:.2f} | {row['run_median_s'] * 1e3:.1f} | "
              f"{row['registrations_per_s']:.1f} |")
    print(f"\nfloat32 vs float64 warped points, max error / cloud extent: "
          f"{', '.join(f'{a:.1e}' for a in agree)}")
    out = args.out or os.path.join(HERE, "results", f"core_{info['platform']}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(result, fh, indent=2)
    print("wrote", out)


if __name__ == "__main__":
    main()
