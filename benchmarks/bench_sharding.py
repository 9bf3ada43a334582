"""Scaling of batched registration and of the insertion grid over devices.

For each device count k (1, 2, 4, 8, up to what JAX sees), on a 1-D mesh of the
first k local devices (``tpsn_jax.batch_mesh(k)``):

* **library**: one test cloud registered (bidirectional TPS-RPM, lfd defaults)
  against a library of ``--demos`` padded demo clouds of ``--n`` points, split
  over the devices with ``tpsn_jax.sharded_vmap``; compile time, median/min of
  ``--repeat`` runs, fits/s and efficiency ``thr_k / (k thr_1)``;
* **batch**: the same through the batch axis of the call,
  ``tj.tps_rpm_bij(demos, test, batch="sources", mesh=...)`` (validation and padding
  included), demos split over devices (first-call time includes compilation);
* **grid** (``--grid quick|full``): wall time of ``tpsn-jax insertion``'s grid
  with every batch of episodes split over the mesh.

Emulated CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=4``)
share the machine's cores, so they show that the sharded path works, not
speed-up; real scaling needs several accelerators.

Usage: ``python benchmarks/bench_sharding.py [--demos 10000] [--n 150] [--grid none]
[--out benchmarks/results/sharding_<platform>.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

import tpsn_jax as tj  # noqa: E402
import tpsn_jax.sim  # noqa: E402,F401  (sets the CPU flag MJX needs before jax starts)
import jax  # noqa: E402


def library(n_demos, n, seed=0):
    """``n_demos`` demo clouds of 60-100 % of ``n`` valid points (padded), one test cloud."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.0, 0.3, size=(n, 3)) + [0.5, -0.15, 0.7]
    demos = base[None] + 0.02 * rng.normal(size=(n_demos, 1, 3)) \
        + 0.01 * np.sin(6.0 * base[None] + rng.uniform(0, 6, size=(n_demos, 1, 3)))
    masks = np.arange(n)[None, :] < rng.integers(int(0.6 * n), n + 1, size=(n_demos, 1))
    test = base + 0.015 * np.sin(5.0 * base[:, ::-1])
    return demos.astype(np.float32), masks, test.astype(np.float32)


def _one(x_nd, mask_n, y_md):
    res = tj.tps_rpm_bij(tj.Cloud.create(x_nd, mask=mask_n), y_md)
    return res.cost


def bench_library(k, demos, masks, test, repeat):
    mapped = tj.sharded_vmap(_one, tj.batch_mesh(k), in_axes=(0, 0, None))
    t0 = time.perf_counter()
    lowered, placed, b = mapped.lower(demos, masks, test)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*placed))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*placed))
        times.append(time.perf_counter() - t0)
    return dict(devices=k, demos=int(b), compile_s=compile_s, run_median_s=float(np.median(times)),
                run_min_s=float(np.min(times)), fits_per_s=float(b / np.median(times)))


def bench_bank(k, demos, masks, test, repeat):
    """``register(..., batch="sources", mesh=...)``: the demos split over k devices."""
    mesh = tj.batch_mesh(k)
    sources = tj.Cloud.create(demos, mask=masks)

    def run():
        return tj.tps_rpm_bij(sources, test, batch="sources", mesh=mesh).cost

    t0 = time.perf_counter()
    jax.block_until_ready(run())
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(run())
        times.append(time.perf_counter() - t0)
    b = demos.shape[0]
    return dict(devices=k, demos=int(b), first_call_s=first_s, run_median_s=float(np.median(times)),
                run_min_s=float(np.min(times)), fits_per_s=float(b / np.median(times)))


def bench_grid(k, mode):
    from tpsn_jax.sim import experiment

    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        experiment.run(mode, out, mesh=tj.batch_mesh(k))
        wall = time.perf_counter() - t0
        with open(os.path.join(out, "episodes.json")) as fh:
            n_episodes = sum(1 for r in json.load(fh)["records"] if "success" in r)
    return dict(devices=k, mode=mode, episodes=n_episodes, wall_s=wall,
                episodes_per_s=n_episodes / wall)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demos", type=int, default=10_000)
    parser.add_argument("--n", type=int, default=150)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--grid", choices=("none", "toy", "quick", "full"), default="none")
    parser.add_argument("--max-devices", type=int, default=8)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    n_local = len(jax.local_devices())
    counts = [k for k in (1, 2, 4, 8) if k <= min(n_local, args.max_devices)]
    dev = jax.devices()[0]
    device = f"{dev.platform}: {dev.device_kind} x{n_local}"
    demos, masks, test = library(args.demos, args.n)
    rows = [bench_library(k, demos, masks, test, args.repeat) for k in counts]
    for r in rows:
        r["efficiency"] = r["fits_per_s"] / (r["devices"] * rows[0]["fits_per_s"])
    banks = [bench_bank(k, demos, masks, test, args.repeat) for k in counts]
    for r in banks:
        r["efficiency"] = r["fits_per_s"] / (r["devices"] * banks[0]["fits_per_s"])
    grid = [bench_grid(k, args.grid) for k in counts] if args.grid != "none" else []
    for r in grid:
        r["efficiency"] = grid[0]["wall_s"] / (r["devices"] * r["wall_s"])

    print(f"device: {device}; jax {jax.__version__}; library of {args.demos} demos, N={args.n}")
    print(f"{'devices':>8} {'compile s':>10} {'run ms':>10} {'fits/s':>12} {'efficiency':>11}")
    for r in rows:
        print(f"{r['devices']:>8} {r['compile_s']:>10.2f} {r['run_median_s'] * 1e3:>10.1f} "
              f"{r['fits_per_s']:>12.0f} {r['efficiency']:>11.2f}")
    print('batch axis (tj.tps_rpm_bij(..., batch="sources", mesh=...)):')
    for r in banks:
        print(f"{r['devices']:>8} {r['first_call_s']:>10.2f} {r['run_median_s'] * 1e3:>10.1f} "
              f"{r['fits_per_s']:>12.0f} {r['efficiency']:>11.2f}")
    for r in grid:
        print(f"grid {r['mode']} on {r['devices']} device(s): {r['episodes']} episodes in "
              f"{r['wall_s']:.1f} s ({r['episodes_per_s']:.1f}/s, efficiency {r['efficiency']:.2f})")
    result = dict(device=device, jax=jax.__version__, demos=args.demos, n=args.n,
                  library=rows, bank=banks, grid=grid, date=time.strftime("%Y-%m-%d"))
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                   f"sharding_{dev.platform}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
