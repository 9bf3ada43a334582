"""The two physics backends of the insertion task on the same episodes: MJX vs C MuJoCo.

Both backends track the same joint targets (the same JAX IK) in the same scene
file with the same controller and success check; only the physics engine
differs (MJX's JAX collision and solver code vs MuJoCo's C code).  Runs a grid
(``--mode quick``: every method of the quick grid; ``--mode full-tps``: the
full grid of TPS-RPM) on both and reports the agreement of success and of the
failure reason, every disagreement with both margins, the speed of each
backend, and how far the final needle poses differ.

Usage::

    python benchmarks/backend_equivalence.py --mode quick [--out DIR]

writes ``DIR/equivalence_<mode>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from tpsn_jax.sim import experiment

HERE = os.path.dirname(os.path.abspath(__file__))


def run(mode: str):
    grid_mode, methods = ("quick", None) if mode == "quick" else ("full", ["tps-rpm"])
    out = {}
    for backend in ("mujoco", "mjx"):
        t0 = time.perf_counter()
        data = experiment.run_grid(grid_mode, methods=methods, backend=backend)
        out[backend] = dict(data=data, wall_s=time.perf_counter() - t0)
    return out


def compare(out) -> dict:
    key = lambda r: (r["method"], r["setting"], r["offset"], r["seed"])
    a = {key(r): r for r in out["mujoco"]["data"]["records"] if "success" in r}
    b = {key(r): r for r in out["mjx"]["data"]["records"] if "success" in r}
    keys = sorted(a)
    same = [a[k]["success"] == b[k]["success"] for k in keys]
    same_reason = [a[k]["reason"] == b[k]["reason"] for k in keys]
    both_ok = [k for k in keys if a[k]["success"] and b[k]["success"]]
    dis = []
    for k in keys:
        if a[k]["success"] != b[k]["success"]:
            dis.append(dict(method=k[0], setting=k[1], offset_cm=round(k[2] * 100, 2), seed=k[3],
                            **{f"{side}_{f}": r[f] for side, r in (("c", a[k]), ("mjx", b[k]))
                               for f in ("success", "reason", "depth", "lateral", "angle_deg")},
                            cmd_entry_mm=a[k].get("cmd_entry_mm"),
                            cmd_tilt_deg=a[k].get("cmd_tilt_deg")))
    depth = np.array([abs(a[k]["depth"] - b[k]["depth"]) for k in both_ok])
    lat = np.array([abs(a[k]["lateral"] - b[k]["lateral"]) for k in both_ok])
    timing = {be: dict(wall_s=o["wall_s"],
                       execute_s=sum(r["timings"]["execute_run"] + r["timings"]["execute_compile"]
                                     for r in o["data"]["records"] if "timings" in r))
              for be, o in out.items()}
    n = len(keys)
    confusion = {}
    for k in keys:
        if a[k]["reason"] != b[k]["reason"]:
            pair = f"C: {a[k]['reason']} / MJX: {b[k]['reason']}"
            confusion[pair] = confusion.get(pair, 0) + 1
    return dict(episodes=n, success_agreement=float(np.mean(same)), reason_confusion=confusion,
                reason_agreement=float(np.mean(same_reason)), disagreements=dis,
                successes={be: int(sum(r["success"] for r in o["data"]["records"]
                                       if "success" in r)) for be, o in out.items()},
                both_succeed=len(both_ok),
                depth_diff_mm_median_max=[float(np.median(depth) * 1e3) if len(depth) else None,
                                          float(depth.max() * 1e3) if len(depth) else None],
                lateral_diff_mm_median_max=[float(np.median(lat) * 1e3) if len(lat) else None,
                                            float(lat.max() * 1e3) if len(lat) else None],
                timing=timing, machine=experiment.machine_name())


def markdown(mode, c) -> str:
    lines = [f"Backend equivalence, {mode} ({c['episodes']} episodes, {c['machine']}):", "",
             f"* success agrees on {c['success_agreement'] * 100:.1f} % of the episodes, the "
             f"failure reason on {c['reason_agreement'] * 100:.1f} %; successes C "
             f"{c['successes']['mujoco']} / MJX {c['successes']['mjx']};",
             f"* where both succeed ({c['both_succeed']}), final depth differs by "
             f"{c['depth_diff_mm_median_max'][0]:.2f} mm median / "
             f"{c['depth_diff_mm_median_max'][1]:.2f} mm max, lateral by "
             f"{c['lateral_diff_mm_median_max'][0]:.2f} / {c['lateral_diff_mm_median_max'][1]:.2f}"
             " mm;" if c["both_succeed"] else "* no episode succeeds on both backends;",
             f"* wall time (grid, compilation included): C MuJoCo "
             f"{c['timing']['mujoco']['wall_s']:.1f} s, MJX {c['timing']['mjx']['wall_s']:.1f} s "
             f"({c['timing']['mjx']['wall_s'] / c['timing']['mujoco']['wall_s']:.1f}x); IK + "
             f"physics alone {c['timing']['mujoco']['execute_s']:.1f} s vs "
             f"{c['timing']['mjx']['execute_s']:.1f} s.", ""]
    if c["reason_confusion"]:
        lines += ["Failure reasons that differ (episodes):", ""]
        lines += [f"* {pair}: {cnt}" for pair, cnt in sorted(c["reason_confusion"].items(),
                                                              key=lambda kv: -kv[1])]
        lines.append("")
    if c["disagreements"]:
        lines += ["| method | setting | offset cm | seed | C: reason, depth mm, lateral mm, angle | "
                  "MJX: reason, depth mm, lateral mm, angle | commanded entry mm / tilt deg |",
                  "|---|---|---|---|---|---|---|"]
        for d in c["disagreements"]:
            lines.append(
                f"| {d['method']} | {d['setting']} | {d['offset_cm']:g} | {d['seed']} | "
                f"{d['c_reason']}, {d['c_depth'] * 1e3:.1f}, {d['c_lateral'] * 1e3:.1f}, "
                f"{d['c_angle_deg']:.1f} | {d['mjx_reason']}, {d['mjx_depth'] * 1e3:.1f}, "
                f"{d['mjx_lateral'] * 1e3:.1f}, {d['mjx_angle_deg']:.1f} | "
                f"{d['cmd_entry_mm']:.1f} / {d['cmd_tilt_deg']:.1f} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=("quick", "full-tps"), default="quick")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "backends"))
    args = parser.parse_args(argv)
    out = run(args.mode)
    c = compare(out)
    os.makedirs(args.out, exist_ok=True)
    text = markdown(args.mode, c)
    print(text)
    with open(os.path.join(args.out, f"equivalence_{args.mode}.md"), "w") as fh:
        fh.write(text + "\n")
    with open(os.path.join(args.out, f"equivalence_{args.mode}.json"), "w") as fh:
        json.dump(c, fh, indent=1)


if __name__ == "__main__":
    main()
