"""Time and memory of reverse mode through the annealed scans, per gradient mode.

For TPS-RPM (3-D clouds of n points, ``n_iter`` outer iterations, 10 Sinkhorn
sweeps) and TPSN-RPM (the insertion scene's sizes scaled), compiles
``jax.grad`` of a scalar loss of the warp (w.r.t. the target cloud and the
final temperature) in each mode and reports:

* ``compile_s``: ``lower().compile()`` time;
* ``run_s``: min over repeats of one ``block_until_ready`` call;
* ``temp_mib``: XLA's temporary buffer size of the compiled program
  (``memory_analysis().temp_size_in_bytes``), the memory reverse mode needs;
* the forward-only program's numbers for reference.

    python benchmarks/bench_gradients.py --out benchmarks/results/gradients_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import tpsn_jax as tj  # noqa: E402
from tpsn_jax.sim import experiment  # noqa: E402


def scene(n, k, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.3, size=(n, 3)).astype(np.float32)
    lin = np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    y = (x @ lin.T + 0.02).astype(np.float32)
    u = rng.normal(size=(k, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = u @ lin.T
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return x, y, x[:k], u.astype(np.float32), y[:k], v.astype(np.float32)


def measure(fn, args, repeat):
    t0 = time.perf_counter()
    comp = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    mem = comp.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
    jax.block_until_ready(comp(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(comp(*args))
        times.append(time.perf_counter() - t0)
    return dict(compile_s=compile_s, run_s=min(times),
                temp_mib=None if temp is None else temp / 2 ** 20)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--sizes", type=int, nargs="*", default=[50, 200])
    ap.add_argument("--n-iter", type=int, nargs="*", default=[20, 80])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        for n_iter in args.n_iter:
            x, y, xs, xu, ys, yv = scene(n, max(n // 4, 4))
            source = tj.Cloud.create(x, xu, sites=xs)
            probe = x[: min(n, 20)]
            kw = dict(n_iter=n_iter, temp_init=0.01, sinkhorn_iters=10)
            for method in ("tps_rpm", "tpsn_rpm"):
                modes = ("unroll", "remat", "implicit") if method == "tps_rpm" else (
                    "unroll", "remat")
                for mode in ("forward",) + modes:
                    def warp(y, tf, mode=mode, method=method):
                        gm = "unroll" if mode == "forward" else mode
                        if method == "tps_rpm":
                            reg = tj.tps_rpm(x, y, grad_mode=gm, temp_final=tf, **kw)
                        else:
                            target = tj.Cloud.create(y, yv, sites=ys)
                            reg = tj.tpsn_rpm(source, target, grad_mode=gm, temp_final=tf, **kw)
                        return jnp.sum(reg.transform(probe) ** 2)
                    fn = warp if mode == "forward" else jax.grad(warp, argnums=(0, 1))
                    r = measure(fn, (y, np.float32(1e-4)), args.repeat)
                    r.update(method=method, mode=mode, n=n, n_iter=n_iter)
                    rows.append(r)
                    print(json.dumps(r), flush=True)
    out = dict(machine=experiment.machine_name(), rows=rows,
               note="run_s: min over repeats (shared, loaded machine: noisy); temp_mib: XLA "
                    "temporary buffers of the compiled program")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(out, fh, indent=1)
    print(markdown(out))


def markdown(out):
    lines = [f"machine: {out['machine']}", "",
             "| method | n | n_iter | mode | run (ms) | compile (s) | temp memory (MiB) |",
             "|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        mem = "-" if r["temp_mib"] is None else f"{r['temp_mib']:.1f}"
        lines.append(f"| {r['method']} | {r['n']} | {r['n_iter']} | {r['mode']} | "
                     f"{r['run_s'] * 1e3:.1f} | {r['compile_s']:.1f} | {mem} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
