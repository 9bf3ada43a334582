"""Insertion-task benchmark: success of each method at offsets 0, 10, 20 cm with default
hyper-parameters, and batched episode throughput (registration + warp + IK + MJX physics).

Usage: ``python benchmarks/bench_sim.py [--batches 16,64] [--out ...json]``
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from tpsn_jax.sim import episodes

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batches", default="16,64")
    parser.add_argument("--out", default=None)
    parser.add_argument("--skip-methods", action="store_true",
                        help="only the throughput runs (skip the per-method success table)")
    args = parser.parse_args()
    dev = jax.devices()[0]
    rows, through = [], []
    for method in (() if args.skip_methods else episodes.METHODS):
        res = episodes.run_episodes(method, [0.0, 0.1, 0.2])
        o = res.outcome
        rows.append(dict(method=method, offsets=[0.0, 0.1, 0.2], success=o.success.tolist(),
                         depth=o.depth.tolist(), lateral=o.lateral.tolist(),
                         angle_deg=np.degrees(o.angle).tolist(), grasped=o.grasped.tolist()))
    for b in (int(v) for v in args.batches.split(",")):
        offsets = np.linspace(0.0, 0.2, b)
        res = episodes.run_episodes("tps_rpm", offsets)
        t = res.timings
        total = t["register_run"] + t["execute_run"]
        through.append(dict(batch=b, **t, episodes_per_s=b / total,
                            physics_steps=res.physics_steps,
                            env_steps_per_s=b * res.physics_steps / t["execute_run"],
                            success_rate=float(np.mean(res.outcome.success))))
    print(f"device: {dev.platform} ({dev.device_kind}), {os.cpu_count()} cores, jax {jax.__version__}\n")
    print("| method | offset 0 | offset 10 cm | offset 20 cm | angle at 10 / 20 cm (deg) |")
    print("|---|---|---|---|---|")
    for r in rows:
        s = ["yes" if v else "no" for v in r["success"]]
        print(f"| {r['method']} | {s[0]} | {s[1]} | {s[2]} | "
              f"{r['angle_deg'][1]:.1f} / {r['angle_deg'][2]:.1f} |")
    print("\n| batch (tps_rpm, offsets 0-20 cm) | register compile s | register run s | "
          "IK+physics compile s | IK+physics run s | episodes/s | physics steps/episode |")
    print("|---|---|---|---|---|---|---|")
    for r in through:
        print(f"| {r['batch']} | {r['register_compile']:.1f} | {r['register_run']:.2f} | "
              f"{r['execute_compile']:.1f} | {r['execute_run']:.2f} | {r['episodes_per_s']:.1f} | "
              f"{r['physics_steps']} |")
    out = args.out or os.path.join(HERE, "results", f"sim_{dev.platform}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(dict(platform=dev.platform, device=dev.device_kind, jax=jax.__version__,
                       methods=rows, throughput=through), fh, indent=2)
    print("wrote", out)


if __name__ == "__main__":
    main()
