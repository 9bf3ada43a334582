"""Insertion-episode throughput of both physics backends, side by side in one run.

Batches of TPS-RPM episodes (offsets spread over 0-20 cm): registration + pose
warp (one ``jit(vmap)``), then IK and physics in chunks, on MJX and on
MuJoCo's threaded C simulator (the same scene, controller and checks).  Compile
and run times apart; a second call of the same batch shows the warm run.

Usage: ``python benchmarks/bench_sim.py [--batches 64,256] [--backends mujoco,mjx] [--out ...json]``
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from tpsn_jax.sim import episodes, experiment

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batches", default="64,256")
    parser.add_argument("--backends", default="mujoco,mjx")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    dev = jax.devices()[0]
    rows = []
    hp = dict(temp_final=1e-5)
    for backend in args.backends.split(","):
        for b in (int(v) for v in args.batches.split(",")):
            offsets = np.linspace(0.0, 0.2, b)
            for call in ("first", "warm"):
                res = episodes.run_episodes("tps-rpm", offsets, hp, fixed=dict(rot_coef=0.0),
                                            backend=backend, chunk=b)
                t = res.timings
                rows.append(dict(backend=res.backend, batch=b, call=call, **t,
                                 episodes_per_s=b / (t["register_run"] + t["execute_run"]),
                                 physics_steps=res.physics_steps,
                                 success_rate=float(np.mean(res.outcome.success))))
    print(f"{experiment.machine_name()}\n")
    print("| backend | batch | call | register compile s | register run s | IK+physics compile s | "
          "IK+physics run s | episodes/s (run) | successes |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['batch']} | {r['call']} | {r['register_compile']:.1f} | "
              f"{r['register_run']:.2f} | {r['execute_compile']:.1f} | {r['execute_run']:.2f} | "
              f"{r['episodes_per_s']:.0f} | {r['success_rate'] * 100:.0f} % |")
    out = args.out or os.path.join(HERE, "results", f"sim_{dev.platform}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(dict(machine=experiment.machine_name(), rows=rows), fh, indent=2)
    print("wrote", out)


if __name__ == "__main__":
    main()
