"""Trajectory-aware registration experiments (seed 001 §3.4): pick a bottle out of a box
with a distractor, and fold a towel's edge onto a tape mark.

For every test scene, three methods transfer the K demonstrations:
``single_demo`` (the demo with the lowest TPS-RPM cost, alone), ``ablated``
(the joint solve without the variance term) and ``trajectory_aware``.  All
test scenes of one method run as one ``vmap`` (one compile).

Metrics: box — horizontal distance from the transferred grasp point to the
test bottle's axis, success if under 2 cm; towel — distance along the towel
from the transferred fold end point to the test tape, success if under 2 cm.

Usage: ``python benchmarks/multidemo_experiments.py [--tests 50]``; writes
``benchmarks/results/multidemo_{box,towel}.{png,json}`` and ``multidemo.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import tpsn_jax as tj
from tpsn_jax._src import multidemo_scenes as scenes

HERE = os.path.dirname(os.path.abspath(__file__))
MODES = ("single_demo", "ablated", "trajectory_aware")
TOLERANCE = 0.02


def run_mode(task, mode, end_step):
    f32 = lambda a: np.asarray(a, np.float32)
    demo_clouds, demo_traj = f32(task["demo_clouds"]), f32(task["demo_trajectories"])

    def one(test_cloud, test_mask):
        res = tj.trajectory_aware_registration(demo_clouds, demo_traj, test_cloud,
                                               demo_cloud_masks=task["demo_masks"],
                                               test_mask=test_mask, mode=mode)
        return res.mean_trajectory, res.warped_trajectories, jax.vmap(lambda f, x: f(x))(
            res.warps, demo_clouds)

    fn = jax.jit(jax.vmap(one))
    args = (f32(task["test_clouds"]), task["test_masks"])
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mean, warped, warped_clouds = jax.block_until_ready(compiled(*args))
    run_s = time.perf_counter() - t0
    return np.asarray(mean), np.asarray(warped), np.asarray(warped_clouds), compile_s, run_s


def evaluate(name, task, end_step, error_fn):
    rows, outputs = [], {}
    for mode in MODES:
        mean, warped, warped_clouds, compile_s, run_s = run_mode(task, mode, end_step)
        err = error_fn(mean[:, end_step])
        outputs[mode] = (mean, warped, warped_clouds, err)
        rows.append(dict(experiment=name, method=mode, tests=len(err),
                         success_rate=float(np.mean(err < TOLERANCE)),
                         error_mean=float(err.mean()), error_std=float(err.std()),
                         error_median=float(np.median(err)), compile_s=compile_s,
                         run_s=run_s, per_test_ms=1e3 * run_s / len(err)))
    return rows, outputs


def figure(name, task, outputs, path, view, scene=0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax_idx = (0, 1) if view == "top" else (0, 2)
    labels = ("x [m]", "y [m]") if view == "top" else ("x [m]", "z [m]")
    fig, axes = plt.subplots(1, 3, figsize=(18, 5.5))
    colors = plt.cm.tab10(np.arange(10))
    test = task["test_clouds"][scene][task["test_masks"][scene]]
    for ax, mode in zip(axes, MODES):
        mean, warped, warped_clouds, err = outputs[mode]
        for k in range(warped.shape[1]):
            wc = warped_clouds[scene, k][task["demo_masks"][k]]
            ax.scatter(wc[:, ax_idx[0]], wc[:, ax_idx[1]], s=5, color=colors[k + 1], alpha=0.35)
            ax.plot(warped[scene, k, :, ax_idx[0]], warped[scene, k, :, ax_idx[1]],
                    color=colors[k + 1], lw=1)
        ax.scatter(test[:, ax_idx[0]], test[:, ax_idx[1]], s=9, color="tab:blue", label="test cloud")
        ax.plot(mean[scene, :, ax_idx[0]], mean[scene, :, ax_idx[1]], color="tab:blue", lw=3,
                label="transferred trajectory")
        ax.set_title(f"{name}, {mode}: error {err[scene] * 100:.1f} cm "
                     f"(all tests: success {np.mean(err < TOLERANCE) * 100:.0f} %)")
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_aspect("equal")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--tests", type=int, default=50)
    parser.add_argument("--demos", type=int, default=5)
    args = parser.parse_args()
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)

    box = scenes.box_pick_task(n_demos=args.demos, n_tests=args.tests, seed=0)
    box_err = lambda grasp: np.linalg.norm(grasp[:, :2] - box["test_bottles"], axis=1)
    box_rows, box_out = evaluate("box pick", box, box["grasp_step"], box_err)
    figure("box pick", box, box_out, os.path.join(HERE, "results", "multidemo_box.png"), "top")

    towel = scenes.towel_fold_task(n_demos=args.demos, n_tests=args.tests, seed=0)
    towel_err = lambda end: np.abs(end[:, 0] - towel["test_tapes"])
    towel_rows, towel_out = evaluate("towel fold", towel, -1, towel_err)
    figure("towel fold", towel, towel_out, os.path.join(HERE, "results", "multidemo_towel.png"),
           "side")

    rows = box_rows + towel_rows
    lines = ["| experiment | method | tests | success (< 2 cm) | error mean (cm) | error std (cm) | "
             "error median (cm) | compile s | run s (all tests) | ms / test |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['experiment']} | {r['method']} | {r['tests']} | "
                     f"{r['success_rate'] * 100:.0f} % | {r['error_mean'] * 100:.2f} | "
                     f"{r['error_std'] * 100:.2f} | {r['error_median'] * 100:.2f} | "
                     f"{r['compile_s']:.1f} | {r['run_s']:.2f} | {r['per_test_ms']:.0f} |")
    text = "\n".join(lines)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), jax {jax.__version__}, "
          f"K = {args.demos} demos\n")
    print(text)
    with open(os.path.join(HERE, "results", "multidemo.md"), "w") as fh:
        fh.write(text + "\n")
    for name, rr in (("box", box_rows), ("towel", towel_rows)):
        with open(os.path.join(HERE, "results", f"multidemo_{name}.json"), "w") as fh:
            json.dump(dict(platform=dev.platform, jax=jax.__version__, rows=rr), fh, indent=2)


if __name__ == "__main__":
    main()
