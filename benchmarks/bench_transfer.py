"""Transfer benchmark: each stage of the multi-demo pipeline and the whole pipeline,
K = 5 demonstrations of T = 1,000 steps, 150-point clouds (float32).

Usage: ``python benchmarks/bench_transfer.py [--out benchmarks/results/transfer_<platform>.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import tpsn_jax as tj
from tpsn_jax import datasets as synthetic

HERE = os.path.dirname(os.path.abspath(__file__))


def timed(fn, *args, repeat=5):
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return out, compile_s, float(np.median(times))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    d = synthetic.demo_set(n_demos=args.demos, t_len=args.steps, dt=0.01, n_points=150)
    clouds, poses, forces = (jnp.asarray(d[k], jnp.float32) for k in ("clouds", "poses", "forces"))
    test = jnp.asarray(d["test_cloud"], jnp.float32)
    kp0, kv0 = jnp.eye(3) * 300.0, jnp.eye(3) * 30.0
    rows = []

    reg_fn = lambda c: jax.vmap(lambda x: tj.tps_rpm_bij(x, test))(c)
    regs, c_s, r_s = timed(reg_fn, clouds)
    rows.append(("register K demos (tps_rpm_bij, vmap)", c_s, r_s))

    def warp_fn(f, p, u):
        return jax.vmap(lambda f, p, u: (tj.warp_poses(f, p), tj.warp_vectors(f, p[:, :3, 3], u)))(
            f, p, u)
    (wposes, wforces), c_s, r_s = timed(warp_fn, regs.warp, poses, forces)
    rows.append(("warp poses and forces", c_s, r_s))

    def align_fn(wp, wf):
        feat = lambda p, u: dict(position=p[:, :3, 3], rotation=p[:, :3, :3], force=u)
        ref = feat(wp[0], wf[0])
        def one(p, u):
            res = tj.dtw(tj.trajectory_cost_matrix(ref, feat(p, u)))
            return tj.alignment_index(res, p.shape[0])
        return jax.vmap(one)(wp, wf)
    idx, c_s, r_s = timed(align_fn, wposes, wforces)
    rows.append(("DTW-align K demos to the reference", c_s, r_s))

    take = jax.vmap(lambda a, i: a[i])
    q = take(wposes[:, :, :3, 3], idx)
    u = take(wforces, idx)
    imp_fn = lambda q, u: tj.learn_impedance(q, u, dt=0.01, sigma=1.0, kp0=kp0, kv0=kv0)
    _, c_s, r_s = timed(imp_fn, q, u)
    rows.append(("learn impedance (sigma = 1 s)", c_s, r_s))

    pipe = lambda c, p, u: tj.transfer_demos(c, p, u, test, dt=0.01, kp0=kp0, kv0=kv0)
    _, c_s, r_s = timed(pipe, clouds, poses, forces)
    rows.append(("full pipeline (transfer_demos)", c_s, r_s))

    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {os.cpu_count()} cores, jax {jax.__version__}")
    print(f"K = {args.demos} demos, T = {args.steps} steps, 150-point clouds, float32\n")
    print("| stage | compile s | run ms (median of 5) |\n|---|---|---|")
    for name, c_s, r_s in rows:
        print(f"| {name} | {c_s:.2f} | {r_s * 1e3:.1f} |")
    out = args.out or os.path.join(HERE, "results", f"transfer_{dev.platform}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(dict(platform=dev.platform, device=dev.device_kind, jax=jax.__version__,
                       demos=args.demos, steps=args.steps,
                       rows=[dict(stage=n, compile_s=c, run_s=r) for n, c, r in rows]), fh, indent=2)
    print("wrote", out)


if __name__ == "__main__":
    main()
