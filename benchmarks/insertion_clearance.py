"""Table I / Fig. 5 against the hole's clearance, stiff and compliant insertion.

The protocol is ``results/insertion_clearance/PROTOCOL.md`` (fixed before the runs).  Each
(variant, clearance) is one full grid of ``tpsn_jax.sim.experiment.run`` in its own folder
``<out>/<variant>_<c>mm/`` (``episodes.json.gz``, both tables, grid summary); a folder that
already holds its episodes is skipped, so the sweep resumes.  ``--summarize`` (also run after
the grids) writes ``sweep.md``, ``sweep.json`` and the figures from every finished folder.

    python -m benchmarks.insertion_clearance --clearances 2.5,5,10,1,20
    python -m benchmarks.insertion_clearance --compliant --clearances 2.5,5
    python -m benchmarks.insertion_clearance --learned --clearances 2.5,5,10,1,20
    python -m benchmarks.insertion_clearance --summarize
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import shutil
import sys
import time

import numpy as np

OUT = os.path.join("benchmarks", "results", "insertion_clearance")
VARIANTS = ("stiff", "compliant")


def folder(out: str, variant: str, clearance_mm: float) -> str:
    return os.path.join(out, f"{variant}_{clearance_mm:g}mm")


def _write_atomic(path: str, text: str):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def run_one(out: str, variant: str, clearance_mm: float, mode: str = "full") -> dict:
    """One full grid; returns its run record (wall time, load averages)."""
    from tpsn_jax.sim import experiment, insertion

    where = folder(out, variant, clearance_mm)
    compliance = insertion.Compliance() if variant == "compliant" else None
    task = insertion.Task(clearance=clearance_mm / 1000, compliance=compliance)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    experiment.run(mode, where, task=task, backend="mujoco")
    wall = time.perf_counter() - t0
    raw = os.path.join(where, "episodes.json")
    with open(raw, "rb") as src, gzip.open(raw + ".gz.tmp", "wb") as dst:
        shutil.copyfileobj(src, dst)
    os.replace(raw + ".gz.tmp", raw + ".gz")
    os.remove(raw)
    record = dict(variant=variant, clearance_mm=clearance_mm, mode=mode, wall_s=round(wall, 1),
                  load_before=[round(v, 2) for v in load0],
                  load_after=[round(v, 2) for v in os.getloadavg()],
                  machine=experiment.machine_name(),
                  finished=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    _write_atomic(os.path.join(where, "run.json"), json.dumps(record, indent=2) + "\n")
    return record


def learned_row(out: str, variant: str, clearance_mm: float, steps: int = 30,
                lr: float = 0.05) -> dict:
    """TPSN-RPM with learned normal weights at one clearance (held-out protocol).

    Tuned by the gradient tuning of ``benchmarks/gradient_tuning.py`` (its defaults: 30 Adam
    steps, step 0.05, rotation prior none, final temperature 1e-5) on the surrogate of this
    clearance's tuning episodes (seeds 0-1, every offset), then simulated on the held-out
    episodes (seeds 2-3) of the same scene variant.  Written to ``<variant>_<c>mm/learned.json``.
    """
    from tpsn_jax.sim import experiment, insertion, tuning

    compliance = insertion.Compliance() if variant == "compliant" else None
    task = insertion.Task(clearance=clearance_mm / 1000, compliance=compliance)
    demo = insertion.demonstration(task)
    offsets, seeds, tune_seeds = experiment.settings("full")
    held = [s for s in seeds if s not in tune_seeds]
    rows = lambda ss: [(o, s) for o in range(len(offsets)) for s in ss]
    shifts = lambda rr: np.stack([experiment.pad_shift(s, o) for o, s in rr])
    t_rows, h_rows = rows(tune_seeds), rows(held)
    problem = tuning.tuning_problem(np.array([offsets[o] for o, _ in t_rows]), shifts(t_rows),
                                    demo)
    fixed = dict(rot_coef=experiment.ROT_PRIORS["none"], temp_final=1e-5)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    res = tuning.tune("tpsn-rpm", problem, n_steps=steps, learning_rate=lr,
                      learn_normal_weights=True, fixed=fixed)
    succ, outcome, _ = tuning.evaluate("tpsn-rpm", res.hyper,
                                       np.array([offsets[o] for o, _ in h_rows]),
                                       shifts(h_rows), theta=res.theta, demo=demo,
                                       backend="mujoco")
    by = np.zeros(len(offsets))
    for (o, _), s in zip(h_rows, np.asarray(succ)):
        by[o] += float(s) / len(held)
    record = dict(method="tpsn-rpm + learned normal weights", variant=variant,
                  clearance_mm=clearance_mm, success_rate=float(np.mean(succ)),
                  success_by_offset=by.tolist(), held_out_episodes=len(h_rows),
                  reasons={r: int(np.sum(np.asarray(outcome.reason) == i))
                           for i, r in enumerate(insertion.REASONS)
                           if np.any(np.asarray(outcome.reason) == i)},
                  hyper=res.hyper, theta=np.asarray(res.theta).tolist(), steps=steps, lr=lr,
                  surrogate_first_best=[float(res.history[0]), float(res.history[res.best_step])],
                  wall_s=round(time.perf_counter() - t0, 1),
                  load_before=[round(v, 2) for v in load0], machine=experiment.machine_name())
    where = folder(out, variant, clearance_mm)
    os.makedirs(where, exist_ok=True)
    _write_atomic(os.path.join(where, "learned.json"), json.dumps(record, indent=2) + "\n")
    return record


def _finished(out: str):
    """``{(variant, clearance_mm): folder}`` of every folder with its episodes."""
    found = {}
    for path in sorted(glob.glob(os.path.join(out, "*mm", "episodes.json.gz"))):
        name = os.path.basename(os.path.dirname(path))
        variant, c = name.rsplit("_", 1)
        found[(variant, float(c[:-2]))] = os.path.dirname(path)
    return found


def summarize(out: str) -> dict:
    """Tables over the finished folders: success per protocol, settings succeeding, reasons."""
    from tpsn_jax.sim import experiment

    result = {}
    for (variant, c), where in sorted(_finished(out).items()):
        data = experiment.load_records(os.path.join(where, "episodes.json.gz"))
        tables = experiment.tables_from_records(data)
        summ = experiment.grid_summary(data)
        entry = dict(offsets_cm=tables["per-offset"]["offsets_cm"], methods={})
        for name in tables["per-offset"]["methods"]:
            po, ho = tables["per-offset"]["methods"][name], tables["held-out"]["methods"][name]
            recs = [r for r in data["records"] if r.get("method") == name and "success" in r]
            e_mm = np.array([r["cmd_entry_mm"] for r in recs])
            ok = np.array([r["success"] for r in recs])
            blocked = np.array([r["reason"].startswith("blocked") for r in recs])
            entry["methods"][name] = dict(
                blocked_entry_above_clearance=[int(np.sum(blocked & (e_mm > c))),
                                               int(blocked.sum())],
                success_entry_within=[int(np.sum(ok & (e_mm <= c))),
                                      int(np.sum(ok & (e_mm <= c + 0.5))), int(ok.sum())],
                per_offset=po["success_rate"], held_out=ho["success_rate"],
                per_offset_by_offset=po["success_by_offset"],
                held_out_by_offset=ho["success_by_offset"], settings=po["settings"],
                settings_succeeding_by_offset=po["settings_succeeding_by_offset"],
                grid_success=float(np.mean([r["success"] for r in recs])),
                reasons=summ[name]["reasons"],
                held_out_setting=summ[name]["held_out_setting"]["by_offset"])
        learned = os.path.join(where, "learned.json")
        if os.path.exists(learned):
            with open(learned) as fh:
                entry["learned"] = json.load(fh)
        run = os.path.join(where, "run.json")
        if os.path.exists(run):
            with open(run) as fh:
                entry["run"] = json.load(fh)
        result[f"{variant}_{c:g}mm"] = dict(variant=variant, clearance_mm=c, **entry)
    return result


def _entry_stats(out: str):
    """Per method and offset: commanded entry error and tilt over the grid (the 2.5 mm run)."""
    from tpsn_jax.sim import experiment

    found = _finished(out)
    ref = found.get(("stiff", 2.5)) or next(iter(found.values()))
    data = experiment.load_records(os.path.join(ref, "episodes.json.gz"))
    stats = {}
    for r in data["records"]:
        if "success" in r:
            stats.setdefault(r["method"], {}).setdefault(r["offset"], []).append(
                (r["cmd_entry_mm"], r["cmd_tilt_deg"], r["success"], r["reason"]))
    return data, stats


def figures(out: str, summary: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    for variant in VARIANTS:
        rows = sorted((v for v in summary.values() if v["variant"] == variant),
                      key=lambda v: v["clearance_mm"])
        if not rows:
            continue
        methods = list(rows[0]["methods"])
        offs = rows[0]["offsets_cm"]
        cl = [v["clearance_mm"] for v in rows]
        fig, axes = plt.subplots(2, len(methods), figsize=(3.2 * len(methods), 6.2),
                                 squeeze=False)
        for j, name in enumerate(methods):
            for i, (key, label) in enumerate((("per_offset_by_offset", "per-offset"),
                                              ("held_out_by_offset", "held-out"))):
                ax = axes[i, j]
                z = np.array([v["methods"][name][key] for v in rows]) * 100
                ax.imshow(z, origin="lower", aspect="auto", vmin=0, vmax=100, cmap="viridis")
                for a in range(z.shape[0]):
                    for b in range(z.shape[1]):
                        ax.text(b, a, f"{z[a, b]:.0f}", ha="center", va="center", fontsize=6,
                                color="w" if z[a, b] < 60 else "k")
                ax.set_xticks(range(len(offs)), [f"{o:g}" for o in offs], fontsize=7)
                ax.set_yticks(range(len(cl)), [f"{c:g}" for c in cl], fontsize=7)
                ax.set_title(f"{name}\n{label}", fontsize=8)
                if j == 0:
                    ax.set_ylabel("clearance per side (mm)")
                if i == 1:
                    ax.set_xlabel("offset (cm)")
        fig.suptitle(f"Insertion success (%) over offset x clearance, {variant} insertion",
                     fontsize=10)
        fig.tight_layout()
        save_figure(fig, os.path.join(out, f"fig5_heatmap_{variant}.png"), dpi=110)
        plt.close(fig)

        colors = dict(zip(methods, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
        fig, axes = plt.subplots(1, len(rows), figsize=(3.3 * len(rows), 3.4), squeeze=False)
        for ax, v in zip(axes[0], rows):
            for name in methods:
                e = v["methods"][name]
                ax.plot(offs, np.asarray(e["per_offset_by_offset"]) * 100, "-o", ms=3,
                        color=colors[name], label=f"{name}")
                ax.plot(offs, np.asarray(e["held_out_by_offset"]) * 100, "--", lw=1,
                        color=colors[name])
            ax.set_ylim(-5, 105)
            ax.set_title(f"clearance {v['clearance_mm']:g} mm", fontsize=9)
            ax.set_xlabel("offset (cm)")
        axes[0, 0].set_ylabel("success (%): per-offset -, held-out --")
        axes[0, 0].legend(fontsize=6)
        fig.suptitle(f"Fig. 5 at each clearance, {variant} insertion", fontsize=10)
        fig.tight_layout()
        save_figure(fig, os.path.join(out, f"fig5_family_{variant}.png"), dpi=110)
        plt.close(fig)

    data, stats = _entry_stats(out)
    clear = sorted({v["clearance_mm"] for v in summary.values()})
    methods = list(stats)
    fig, axes = plt.subplots(2, len(methods), figsize=(3.3 * len(methods), 6.4), squeeze=False)
    for j, name in enumerate(methods):
        offs = sorted(stats[name])
        for i, (col, label) in enumerate(((0, "commanded entry error (mm)"),
                                          (1, "commanded final tilt (deg)"))):
            ax = axes[i, j]
            vals = [np.array([s[col] for s in stats[name][o]]) for o in offs]
            finite = [v[np.isfinite(v)] for v in vals]
            ax.boxplot(finite, positions=np.arange(len(offs)), widths=0.6, showfliers=False,
                       medianprops=dict(color="k"))
            ax.set_xticks(range(len(offs)), [f"{o * 100:g}" for o in offs], fontsize=7)
            ax.set_yscale("log")
            ax.set_ylim(bottom=0.1 if col == 0 else 0.05)
            if col == 0:
                for c in clear:
                    ax.axhline(c, color="tab:red", lw=0.8, ls=":")
                    ax.text(len(offs) - 0.5, c, f"{c:g}", color="tab:red", fontsize=6,
                            va="bottom", ha="right")
            ax.set_title(name, fontsize=8)
            ax.set_xlabel("offset (cm)")
            if j == 0:
                ax.set_ylabel(label)
    fig.suptitle("Commanded entry error and final tilt over the whole grid (stiff 2.5 mm run)\n"
                 "boxes: quartiles, whiskers 1.5 IQR; red: the sweep's clearances (mm); needles "
                 "that never reach the pad left out", fontsize=9)
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "entry_tilt.png"), dpi=110)
    plt.close(fig)


def markdown(summary: dict) -> str:
    lines = []
    for variant in VARIANTS:
        rows = sorted((v for v in summary.values() if v["variant"] == variant),
                      key=lambda v: v["clearance_mm"])
        if not rows:
            continue
        methods = list(rows[0]["methods"])
        offs = rows[0]["offsets_cm"]
        lines += [f"## {variant} insertion", "",
                  "Success rate, per-offset (paper's protocol) / held-out, and the grid's mean "
                  "success:", "", "| clearance | " + " | ".join(methods) + " |",
                  "|---|" + "---|" * len(methods)]
        for v in rows:
            lines.append(f"| {v['clearance_mm']:g} mm | " + " | ".join(
                f"{v['methods'][m]['per_offset'] * 100:.1f} / "
                f"{v['methods'][m]['held_out'] * 100:.1f}"
                f" % (grid {v['methods'][m]['grid_success'] * 100:.1f} %)" for m in methods)
                + " |")
        lines += ["", "Success by offset (" + ", ".join(f"{o:g}" for o in offs)
                  + " cm), per-offset protocol:", "",
                  "| clearance | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for v in rows:
            lines.append(f"| {v['clearance_mm']:g} mm | " + " | ".join(
                " / ".join(f"{x * 100:.0f}" for x in v["methods"][m]["per_offset_by_offset"])
                for m in methods) + " |")
        lines += ["", "Held-out protocol by offset (fifth column: TPSN-RPM with learned normal "
                  "weights, tuned by gradient on this clearance's tuning seeds only; beyond the "
                  "paper):", "",
                  "| clearance | " + " | ".join(methods) + " | tpsn-rpm + learned weights |",
                  "|---|" + "---|" * (len(methods) + 1)]
        for v in rows:
            lrn = v.get("learned")
            cell = ("-" if lrn is None else f"{lrn['success_rate'] * 100:.1f} %: " + " / ".join(
                f"{x * 100:.0f}" for x in lrn["success_by_offset"]))
            lines.append(f"| {v['clearance_mm']:g} mm | " + " | ".join(
                " / ".join(f"{x * 100:.0f}" for x in v["methods"][m]["held_out_by_offset"])
                for m in methods) + f" | {cell} |")
        lines += ["", "Grid settings succeeding in every episode at each offset (of 36 / 108 / "
                  "108 / 216):", "", "| clearance | " + " | ".join(methods) + " |",
                  "|---|" + "---|" * len(methods)]
        for v in rows:
            lines.append(f"| {v['clearance_mm']:g} mm | " + " | ".join(
                " / ".join(str(x) for x in v["methods"][m]["settings_succeeding_by_offset"])
                for m in methods) + " |")
        from tpsn_jax.sim import insertion

        seen = {r for v in rows for m in methods for r in v["methods"][m]["reasons"]}
        reasons = [r for r in insertion.REASONS if r in seen]
        lines += ["", "Outcomes over the whole grid (episodes):", "",
                  "| clearance | method | " + " | ".join(reasons) + " |",
                  "|---|---|" + "---|" * len(reasons)]
        for v in rows:
            for m in methods:
                lines.append(f"| {v['clearance_mm']:g} mm | {m} | " + " | ".join(
                    str(v["methods"][m]["reasons"].get(r, 0)) for r in reasons) + " |")
        lines += ["", "The mechanism: blocked episodes whose commanded entry error exceeds the "
                  "clearance (of all blocked), and successes whose entry error is within the "
                  "clearance / within it + 0.5 mm (of all successes):", "",
                  "| clearance | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for v in rows:
            cells = []
            for m in methods:
                b_, s_ = (v["methods"][m]["blocked_entry_above_clearance"],
                          v["methods"][m]["success_entry_within"])
                cells.append(f"blocked {b_[0]} of {b_[1]}; success {s_[0]} / {s_[1]} of {s_[2]}")
            lines.append(f"| {v['clearance_mm']:g} mm | " + " | ".join(cells) + " |")
        lines += ["", "The held-out setting's median commanded entry error (mm) by offset, and "
                  "its success there (%):", "",
                  "| clearance | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for v in rows:
            lines.append(f"| {v['clearance_mm']:g} mm | " + " | ".join(
                " / ".join(f"{b['cmd_entry_mm']:.1f} ({b['success'] * 100:.0f})"
                           for b in v["methods"][m]["held_out_setting"]) for m in methods) + " |")
        lines += ["", "Runs:", "", "| clearance | wall (s) | load average before / after | "
                  "machine |", "|---|---|---|---|"]
        for v in rows:
            r = v.get("run")
            if r:
                lines.append(f"| {v['clearance_mm']:g} mm | {r['wall_s']} | "
                             f"{r['load_before'][0]} / {r['load_after'][0]} | {r['machine']} |")
        lines.append("")
    return "\n".join(lines)


def entry_markdown(out: str) -> str:
    """Per method and offset: quantiles of the commanded entry error, and the share under each
    clearance (the 2.5 mm run's warps; commanded errors are kinematic)."""
    data, stats = _entry_stats(out)
    clear = (1.0, 2.5, 5.0, 10.0, 20.0)
    lines = ["## Commanded entry error over the grid (the stiff 2.5 mm run)", "",
             "Per offset: median entry error (mm) and the share of the grid's episodes whose "
             "entry error is at most 1 / 2.5 / 5 / 10 / 20 mm:", "",
             "| method | " + " | ".join(f"{o * 100:g} cm" for o in sorted(next(iter(
                 stats.values())))) + " |", "|---|" + "---|" * len(next(iter(stats.values())))]
    for name, by in stats.items():
        cells = []
        for o in sorted(by):
            e = np.array([s[0] for s in by[o]])
            cells.append(f"{np.median(e):.1f}: " + "/".join(
                f"{100 * np.mean(e <= c):.0f}" for c in clear))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clearances", default="2.5,5,10,1,20", help="per side, mm, run order")
    ap.add_argument("--compliant", action="store_true", help="the compliant final descent")
    ap.add_argument("--mode", default="full", choices=("full", "quick", "toy"))
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--summarize", action="store_true", help="only rebuild tables and figures")
    ap.add_argument("--learned", action="store_true",
                    help="the learned-normal-weight TPSN-RPM held-out row at each clearance")
    args = ap.parse_args(argv)
    variant = "compliant" if args.compliant else "stiff"
    if args.learned and not args.summarize:
        for c in (float(v) for v in args.clearances.split(",")):
            if os.path.exists(os.path.join(folder(args.out, variant, c), "learned.json")):
                continue
            rec = learned_row(args.out, variant, c)
            print(f"learned {variant} {c:g} mm: {rec['success_rate'] * 100:.1f} % "
                  f"({rec['wall_s']} s)", flush=True)
    elif not args.summarize:
        for c in (float(v) for v in args.clearances.split(",")):
            where = folder(args.out, variant, c)
            if os.path.exists(os.path.join(where, "episodes.json.gz")):
                print(f"{where}: done, skipped", flush=True)
                continue
            rec = run_one(args.out, variant, c, args.mode)
            print(f"{where}: {rec['wall_s']} s, load {rec['load_before'][0]} -> "
                  f"{rec['load_after'][0]}", flush=True)
    summary = summarize(args.out)
    if not summary:
        print("nothing finished yet", file=sys.stderr)
        return 1
    _write_atomic(os.path.join(args.out, "sweep.json"), json.dumps(summary, indent=2) + "\n")
    _write_atomic(os.path.join(args.out, "sweep.md"), markdown(summary) + "\n"
                  + entry_markdown(args.out))
    figures(args.out, summary)
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
