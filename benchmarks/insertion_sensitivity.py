"""Sensitivity of the insertion experiment (Table I) to the scene and the prior, for all methods.

Variants (fixed with the protocol of :mod:`tpsn_jax.sim.insertion`, before the runs):

* ``observation``: the paper's observation (pads' and hole's corners) vs the
  same plus the needle box's own 8 corners (``Task.observe_needle``);
* ``working height``: the tool's height above the pad at the end of the
  insertion, 1-13 cm (``Task.working_height``; the needle is lengthened so
  the grasp, 4 cm from its trailing end, and the insertion depth stay the
  same; 4 cm is the main table's);
* ``rotation prior``: lfd's z-stiff prior (1e-4, 1e-4, 1e-1) for all four
  methods instead of none.

Every variant runs the full grid of :func:`tpsn_jax.sim.experiment.grids`
at offsets 0, 5, 10, 15, 20 cm with two perturbation seeds: seed 0 tunes the
held-out setting, seed 1 scores it.  Reported per variant and method: the
held-out success by offset, the per-offset best of grid, how many grid
settings succeed at each offset, and the failure reasons over the grid.

Usage::

    python benchmarks/insertion_sensitivity.py [--variants all|name,...] [--out DIR]

writes ``DIR/<variant>.json.gz`` (the episodes; a finished variant is not re-run),
``DIR/sensitivity.md``, ``DIR/sensitivity.json`` and ``DIR/sensitivity.png``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import time

import numpy as np

from tpsn_jax.sim import experiment, insertion, methods

HERE = os.path.dirname(os.path.abspath(__file__))
OFFSETS = (0.0, 0.05, 0.10, 0.15, 0.20)
SEEDS, TUNE_SEEDS = (0, 1), (0,)
HEIGHTS_CM = (1, 3, 5, 7, 9, 11, 13)


def variants() -> dict:
    """``{name: (task, rot_prior, label)}`` of every variant."""
    out = {"paper": (insertion.Task(), "none", "paper's observation, no rotation prior"),
           "observe_needle": (insertion.Task(observe_needle=True), "none",
                              "+ the needle's own corners"),
           "lfd_rot_prior": (insertion.Task(), "lfd", "lfd z-stiff rotation prior")}
    for h in HEIGHTS_CM:
        out[f"height_{h}cm"] = (insertion.Task(working_height=h / 100), "none",
                                f"working height {h} cm")
    return out


def summarise(data) -> dict:
    tables = experiment.tables_from_records(data)
    summary = experiment.grid_summary(data)
    out = {}
    for name, held in tables["held-out"]["methods"].items():
        per = tables["per-offset"]["methods"][name]
        out[name] = dict(held_out=held["success_rate"],
                         held_out_by_offset=held["success_by_offset"],
                         per_offset=per["success_rate"],
                         per_offset_by_offset=per["success_by_offset"],
                         settings=per["settings"],
                         settings_succeeding_by_offset=per["settings_succeeding_by_offset"],
                         reasons=summary[name]["reasons"])
    return out


def markdown(results: dict, labels: dict) -> str:
    offs = " / ".join(f"{o * 100:g}" for o in OFFSETS)
    lines = ["Held-out success (%) by offset (" + offs + " cm), per-offset best of grid (mean), "
             "and grid settings succeeding in both seeds at each offset:", "",
             "| variant | method | held-out by offset | held-out | best of grid | settings "
             "succeeding |", "|---|---|---|---|---|---|"]
    for var, res in results.items():
        for name, e in res.items():
            lines.append(
                f"| {labels[var]} | {name} | "
                + " / ".join(f"{v * 100:.0f}" for v in e["held_out_by_offset"])
                + f" | {e['held_out'] * 100:.0f} | {e['per_offset'] * 100:.0f} | "
                + " / ".join(str(v) for v in e["settings_succeeding_by_offset"])
                + f" of {e['settings']} |")
    return "\n".join(lines)


def figure(results: dict, labels: dict, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    colors = dict(zip(methods.METHODS, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    heights = [h for h in HEIGHTS_CM if f"height_{h}cm" in results]
    if heights:
        ax = axes[0]
        for name in colors:
            vals = [results[f"height_{h}cm"].get(name, {}).get("held_out", np.nan) for h in heights]
            best = [results[f"height_{h}cm"].get(name, {}).get("per_offset", np.nan)
                    for h in heights]
            ax.plot(heights, np.asarray(vals) * 100, "-o", color=colors[name],
                    label=f"{name} held-out")
            ax.plot(heights, np.asarray(best) * 100, ":", color=colors[name])
        ax.set_xlabel("tool height above the pad at the end of the insertion (cm)")
        ax.set_ylabel("success over offsets 0-20 cm (%)")
        ax.set_ylim(-5, 105)
        ax.set_title("Working height (dotted: per-offset best of grid)")
        ax.legend(fontsize=7)
    ax = axes[1]
    others = [v for v in results if not v.startswith("height_")]
    width = 0.8 / max(len(others), 1)
    for i, var in enumerate(others):
        vals = [results[var].get(name, {}).get("held_out", np.nan) for name in colors]
        ax.bar(np.arange(len(colors)) + i * width, np.asarray(vals) * 100, width,
               label=labels[var])
    ax.set_xticks(np.arange(len(colors)) + width * (len(others) - 1) / 2)
    ax.set_xticklabels(list(colors), fontsize=8)
    ax.set_ylabel("held-out success over offsets 0-20 cm (%)")
    ax.set_ylim(0, 105)
    ax.set_title("Observation and rotation prior")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", default="all")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "insertion_sensitivity"))
    parser.add_argument("--backend", default="auto", choices=("auto", "mjx", "mujoco"))
    args = parser.parse_args(argv)
    table = variants()
    names = list(table) if args.variants == "all" else args.variants.split(",")
    unknown = [n for n in names if n not in table]
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {list(table)}")
    os.makedirs(args.out, exist_ok=True)
    labels = {n: table[n][2] for n in table}
    results, timing = {}, {}
    for name in table:
        path = os.path.join(args.out, f"{name}.json.gz")
        if name in names and not os.path.exists(path):
            task, prior, _ = table[name]
            t0 = time.perf_counter()
            data = experiment.run_grid("full", task=task, rot_prior=prior, offsets=OFFSETS,
                                       seeds=SEEDS, tune_seeds=TUNE_SEEDS, backend=args.backend)
            data["wall_time_s"] = time.perf_counter() - t0
            data["machine"] = experiment.machine_name()
            tmp = path + ".tmp"
            with gzip.open(tmp, "wt") as fh:
                json.dump(data, fh, separators=(",", ":"))
            os.replace(tmp, path)
            print(f"{name}: {data['wall_time_s']:.0f} s", flush=True)
        if os.path.exists(path):
            with gzip.open(path, "rt") as fh:
                data = json.load(fh)
            results[name] = summarise(data)
            timing[name] = dict(wall_time_s=data.get("wall_time_s"), machine=data.get("machine"),
                                backend=data.get("backend"))
    text = markdown(results, labels)
    print(text)
    with open(os.path.join(args.out, "sensitivity.md"), "w") as fh:
        fh.write(text + "\n")
    with open(os.path.join(args.out, "sensitivity.json"), "w") as fh:
        json.dump(dict(offsets=OFFSETS, seeds=SEEDS, tune_seeds=TUNE_SEEDS, results=results,
                       labels=labels, timing=timing), fh, indent=1)
    figure(results, labels, os.path.join(args.out, "sensitivity.png"))


if __name__ == "__main__":
    main()
