"""Seed 000 §V-C / Fig. 6: flat-table demonstrations executed on a curved table.

Runs :func:`tpsn_jax.sim.curved_table.run` for the rope (a library of 148
demonstrations) and the towel (3 demonstrations), then writes under ``--out``:

* ``episodes_<task>.json.gz``: everything the run returned (every record);
* ``curved_table.md``: the tables (headline comparison, by amplitude, by half
  period, the grid's settings that meet each claim, the variants);
* ``summary.json``: the numbers of those tables;
* ``success_vs_amplitude.png``, ``angles_vs_amplitude.png``: per method;
* ``fig6_approach.png``: warped approach directions on the curved table (Fig. 6).

``--from-results`` re-renders the tables and figures from saved episodes.
The protocol is in :mod:`tpsn_jax.sim.curved_table`.

    python benchmarks/curved_table.py --out benchmarks/results/curved_table
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import sys

import numpy as np

from tpsn_jax.sim import curved_table as ct
from tpsn_jax import datasets as cs
from tpsn_jax.sim import methods as method_table

TASKS = ("rope", "towel")
TILTED = 0.0186  # "tilted" scenes: amplitude >= 1.86 cm (at least 10 deg of tilt somewhere)


def _write_atomic(path, data: bytes):
    tmp = path + ".tmp"
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def save_episodes(result, out):
    path = os.path.join(out, f"episodes_{result['task']}.json.gz")
    _write_atomic(path, gzip.compress(json.dumps(_jsonable(result)).encode()))
    return path


def load_episodes(out, task):
    with gzip.open(os.path.join(out, f"episodes_{task}.json.gz")) as fh:
        return method_table.canonical_names(json.loads(fh.read()))


# ---- summaries -----------------------------------------------------------------------------------
def _rows(result, variant="protocol", method=None, head=True, **where):
    out = []
    for r in result["records"]:
        if r["variant"] != variant or (method and r["method"] != method):
            continue
        if head and not r["headline"]:
            continue
        if all(np.isclose(r[k], v) for k, v in where.items()):
            out.append(r)
    return out


def _mean(rows, key, scale=1.0):
    vals = [r[key] for r in rows if key in r]
    return float(np.mean(vals)) * scale if vals else float("nan")


def _median(rows, key, scale=1.0):
    vals = [r[key] for r in rows if key in r]
    return float(np.median(vals)) * scale if vals else float("nan")


def _rate(rows, key):
    vals = [bool(r[key]) for r in rows if key in r]
    return float(np.mean(vals)) if vals else float("nan")


def _methods(result):
    return result.get("methods", list(method_table.METHODS))


def headline_summary(result):
    """Per method: headline setting over all scenes, the tilted ones and the paper's table."""
    out = {}
    for m in _methods(result):
        allr = _rows(result, method=m)
        tilted = [r for r in allr if r["amplitude"] >= TILTED - 1e-9]
        paper = [r for r in allr if np.isclose(r["amplitude"], ct.PAPER_AMPLITUDE)
                 and np.isclose(r["half_period"], ct.PAPER_HALF_PERIOD)]
        single = result["timing"].get(f"single/{m}", dict(mean_s=np.nan, std_s=np.nan))
        batch = result["timing"][f"protocol/{m}"]
        out[m] = dict(
            scenes=len(allr), tilted_scenes=len(tilted),
            angle_normal_tilted_deg=_mean(tilted, "angle_normal_deg"),
            angle_normal_tilted_max_deg=max((r["angle_normal_deg"] for r in tilted), default=np.nan),
            angle_vertical_tilted_deg=_mean(tilted, "angle_vertical_deg"),
            table_tilt_tilted_deg=_mean(tilted, "table_tilt_deg"),
            angle_normal_paper_deg=_mean(paper, "angle_normal_deg"),
            angle_vertical_paper_deg=_mean(paper, "angle_vertical_deg"),
            angle_normal_flat_deg=_mean([r for r in allr if r["amplitude"] == 0.0],
                                        "angle_normal_deg"),
            grasp_error_median_cm=_median(allr, "grasp_error_m", 100),
            grasp_error_mean_cm=_mean(allr, "grasp_error_m", 100),
            commanded_penetration_tilted_mm=_mean(tilted, "commanded_penetration_m", 1000),
            reachable=_rate(allr, "reachable"),
            reached=_rate(allr, "reached"), closed=_rate(allr, "held" if result["task"] == "rope"
                                                        else "pinch"),
            feasible=_rate(allr, "feasible"), success=_rate(allr, "success"),
            success_tilted=_rate(tilted, "success"), feasible_tilted=_rate(tilted, "feasible"),
            penetration_max_mm=max((r.get("penetration_m", 0.0) for r in allr), default=0) * 1000,
            penetration_mean_mm=_mean(allr, "penetration_m", 1000),
            shortfall_tilted_mm=_mean(tilted, "shortfall_m", 1000),
            register_single_ms=(1000 * single["mean_s"], 1000 * single["std_s"]),
            register_batched_ms=1000 * batch["per_registration"],
            physics_s=batch.get("physics_s", float("nan")))
    return out


def by_amplitude(result):
    out = {}
    for m in _methods(result):
        out[m] = {}
        for a in result["amplitudes"]:
            rows = _rows(result, method=m, amplitude=a)
            out[m][f"{100 * a:.2f}"] = dict(
                n=len(rows), success=_rate(rows, "success"), feasible=_rate(rows, "feasible"),
                reached=_rate(rows, "reached"), angle_normal_deg=_mean(rows, "angle_normal_deg"),
                angle_vertical_deg=_mean(rows, "angle_vertical_deg"),
                table_tilt_deg=_mean(rows, "table_tilt_deg"),
                grasp_error_cm=_median(rows, "grasp_error_m", 100),
                commanded_penetration_mm=_mean(rows, "commanded_penetration_m", 1000))
    return out


def by_half_period(result, amplitude=ct.PAPER_AMPLITUDE):
    out = {}
    for m in _methods(result):
        out[m] = {}
        for p in result["half_periods"]:
            rows = _rows(result, method=m, amplitude=amplitude, half_period=p)
            out[m][f"{100 * p:.2f}"] = dict(n=len(rows), success=_rate(rows, "success"),
                                            angle_normal_deg=_mean(rows, "angle_normal_deg"),
                                            angle_vertical_deg=_mean(rows, "angle_vertical_deg"),
                                            table_tilt_deg=_mean(rows, "table_tilt_deg"))
    return out


def grid_summary(result, tol_deg=3.0):
    """Per method and setting: mean angles over the tilted scenes, whether the setting's
    approach is perpendicular (mean angle to the normal <= tol) or vertical (<= tol)."""
    out = {}
    for m in _methods(result):
        settings = []
        for c, hp in enumerate(result["grids"][m]):
            rows = [r for r in _rows(result, method=m, head=False) if r["setting"] == c
                    and r["amplitude"] >= TILTED - 1e-9]
            an, av = _mean(rows, "angle_normal_deg"), _mean(rows, "angle_vertical_deg")
            settings.append(dict(setting=c, **hp, angle_normal_deg=an, angle_vertical_deg=av,
                                 grasp_error_cm=_median(rows, "grasp_error_m", 100),
                                 perpendicular=bool(an <= tol_deg), vertical=bool(av <= tol_deg)))
        out[m] = dict(settings=settings, count=len(settings),
                      perpendicular=sum(s["perpendicular"] for s in settings),
                      vertical=sum(s["vertical"] for s in settings))
    return out


def variant_summary(result):
    out = {}
    for variant in ("lfd-rot-prior", "sign-invariant"):
        for m in _methods(result):
            rows = [r for r in _rows(result, variant=variant, method=m)
                    if r["amplitude"] >= TILTED - 1e-9]
            if rows:
                out[f"{variant}/{m}"] = dict(
                    angle_normal_deg=_mean(rows, "angle_normal_deg"),
                    angle_vertical_deg=_mean(rows, "angle_vertical_deg"),
                    grasp_error_cm=_median(rows, "grasp_error_m", 100),
                    commanded_penetration_mm=_mean(rows, "commanded_penetration_m", 1000))
    return out


def selection_summary(result):
    sel = result["selection"]
    s = np.asarray(sel["select_s"])
    return dict(demos=sel["demos"], test_scenes=len(s), mean_s=float(s.mean()),
                std_s=float(s.std()), compile_s=sel["compile_s"], prepare_s=sel["prepare_s"],
                stage_match=float(np.mean(sel["stage_match"])), bucket=sel["bucket"])


def summarize(results):
    return {task: dict(headline=headline_summary(res), by_amplitude=by_amplitude(res),
                       by_half_period=by_half_period(res), grid=grid_summary(res),
                       variants=variant_summary(res), selection=selection_summary(res),
                       machine=res["machine"], mode=res["mode"], wall_s=res["wall_s"],
                       ambiguous_normals=res["ambiguous_normals"],
                       mean_points=float(np.mean(res["cloud_sizes"]["points"])),
                       mean_sites=float(np.mean(res["cloud_sizes"]["sites"])))
            for task, res in results.items()}


# ---- markdown ------------------------------------------------------------------------------------
def _pct(x):
    return "-" if x != x else f"{100 * x:.0f} %"


def _f(x, d=1):
    return "-" if x != x else f"{x:.{d}f}"


def markdown(summary):
    lines = ["# Curved table (seed 000 §V-C, Fig. 6)", ""]
    for task, s in summary.items():
        sel = s["selection"]
        lines += [f"## {task} ({s['mode']} mode; {s['machine']})", "",
                  f"Test clouds: {s['mean_points']:.0f} object points and {s['mean_sites']:.0f} "
                  f"normal sites on average; {s['ambiguous_normals']} ambiguous normal signs. "
                  f"Demonstration selection: {sel['demos']} demonstrations, "
                  f"{1000 * sel['mean_s']:.0f} +- {1000 * sel['std_s']:.0f} ms per test scene "
                  f"(bidirectional TPS-RPM batched over the demonstrations, "
                  f"bucket {sel['bucket']}; "
                  f"compile {sel['compile_s']:.1f} s once), "
                  + (f"the chosen towel demonstration is the test scene's stage in "
                     f"{_pct(sel['stage_match'])} of the scenes. " if task == "towel" else "")
                  + f"Wall time {s['wall_s'] / 60:.1f} min.", "",
                  "Headline settings. Angles on the tilted scenes (amplitude >= 1.86 cm) and on "
                  "the paper's table (2.86 / 31.44 cm); grasp error over all scenes; "
                  "execution rates over all scenes (free gripper, C MuJoCo).", "",
                  "| method | approach vs normal, tilted (deg) | vs vertical, tilted | "
                  "vs normal, paper's table | vs vertical, paper's table | table tilt at grasp | "
                  "grasp error median (cm) | commanded penetration, tilted (mm) | PR2 reach | "
                  "reached | " + ("held" if task == "rope" else "pinch") + " | feasible | "
                  "success | success, tilted | register ms (single) | register ms (batched) |",
                  "|---" * 17 + "|"]
        for m in s["headline"]:
            h = s["headline"][m]
            lines.append(
                f"| {method_table.LABELS[m]} | {_f(h['angle_normal_tilted_deg'])} (max "
                f"{_f(h['angle_normal_tilted_max_deg'])}) | {_f(h['angle_vertical_tilted_deg'])} | "
                f"{_f(h['angle_normal_paper_deg'])} | {_f(h['angle_vertical_paper_deg'])} | "
                f"{_f(h['table_tilt_tilted_deg'])} | {_f(h['grasp_error_median_cm'])} | "
                f"{_f(h['commanded_penetration_tilted_mm'])} | {_pct(h['reachable'])} | "
                f"{_pct(h['reached'])} | {_pct(h['closed'])} | {_pct(h['feasible'])} | "
                f"{_pct(h['success'])} | {_pct(h['success_tilted'])} | "
                f"{_f(h['register_single_ms'][0])} +- {_f(h['register_single_ms'][1])} | "
                f"{_f(h['register_batched_ms'])} |")
        lines += ["", "Physics penetration (deepest finger corner below the table during the "
                  "approach, mm): " + ", ".join(
                      f"{method_table.LABELS[m]} mean {_f(s['headline'][m]['penetration_mean_mm'], 2)} / max "
                      f"{_f(s['headline'][m]['penetration_max_mm'], 2)}" for m in s["headline"])
                  + "; tool-point shortfall on the tilted scenes (mm): " + ", ".join(
                      f"{method_table.LABELS[m]} {_f(s['headline'][m]['shortfall_tilted_mm'])}"
                      for m in s["headline"]) + ".", ""]
        amps = list(next(iter(s["by_amplitude"].values())).keys())
        lines += ["By amplitude (all half periods; success / mean approach angle to the normal "
                  "/ mean table tilt at the grasp):", "",
                  "| method | " + " | ".join(f"A = {a} cm" for a in amps) + " |",
                  "|---" * (len(amps) + 1) + "|"]
        for m in s["by_amplitude"]:
            cells = [f"{_pct(v['success'])} / {_f(v['angle_normal_deg'])} / "
                     f"{_f(v['table_tilt_deg'])}" for v in s["by_amplitude"][m].values()]
            lines.append(f"| {method_table.LABELS[m]} | " + " | ".join(cells) + " |")
        pers = list(next(iter(s["by_half_period"].values())).keys())
        lines += ["", "By half period at A = 2.86 cm (success / approach vs normal / vs vertical, "
                  "deg):", "", "| method | " + " | ".join(f"P = {p} cm" for p in pers) + " |",
                  "|---" * (len(pers) + 1) + "|"]
        for m in s["by_half_period"]:
            cells = [f"{_pct(v['success'])} / {_f(v['angle_normal_deg'])} / "
                     f"{_f(v['angle_vertical_deg'])}" for v in s["by_half_period"][m].values()]
            lines.append(f"| {method_table.LABELS[m]} | " + " | ".join(cells) + " |")
        lines += ["", "Grid (kinematics, tilted scenes): settings whose mean approach is within "
                  "3 deg of the table normal (perpendicular) / of the vertical:", "",
                  "| method | settings | perpendicular | vertical | angle to normal, range (deg) | "
                  "grasp error median, range (cm) |", "|---|---|---|---|---|---|"]
        for m in s["grid"]:
            g = s["grid"][m]
            an = [x["angle_normal_deg"] for x in g["settings"]]
            ge = [x["grasp_error_cm"] for x in g["settings"]]
            lines.append(f"| {method_table.LABELS[m]} | {g['count']} | {g['perpendicular']} | "
                         f"{g['vertical']} | {_f(min(an))}-{_f(max(an))} | "
                         f"{_f(min(ge))}-{_f(max(ge))} |")
        if s["variants"]:
            lines += ["", "Variants (headline settings, tilted scenes, kinematics):", "",
                      "| variant | method | approach vs normal | vs vertical | grasp error median (cm) | "
                      "commanded penetration (mm) |", "|---|---|---|---|---|---|"]
            for key, v in s["variants"].items():
                variant, m = key.split("/")
                lines.append(f"| {variant} | {method_table.LABELS[m]} | {_f(v['angle_normal_deg'])} | "
                             f"{_f(v['angle_vertical_deg'])} | {_f(v['grasp_error_cm'])} | "
                             f"{_f(v['commanded_penetration_mm'])} |")
        lines.append("")
    return "\n".join(lines)


# ---- figures -------------------------------------------------------------------------------------
COLORS = {"tps-rpm": "tab:red", "tps-rpm-then-tpsn": "tab:orange", "tps-rpma": "tab:purple",
          "tpsn-rpm": "tab:blue"}


def plot_rates(summary, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    fig, axes = plt.subplots(2, len(summary), figsize=(5.5 * len(summary), 7.5), squeeze=False)
    for j, (task, s) in enumerate(summary.items()):
        for m in s["by_amplitude"]:
            amps = [float(a) for a in s["by_amplitude"][m]]
            vals = list(s["by_amplitude"][m].values())
            axes[0, j].plot(amps, [100 * v["success"] for v in vals], "o-", color=COLORS[m],
                            label=method_table.LABELS[m])
            axes[0, j].plot(amps, [100 * v["reached"] for v in vals], ":", color=COLORS[m])
            axes[1, j].plot(amps, [v["angle_normal_deg"] for v in vals], "o-", color=COLORS[m],
                            label=method_table.LABELS[m])
        tilt = [v["table_tilt_deg"] for v in next(iter(s["by_amplitude"].values())).values()]
        axes[1, j].plot(amps, tilt, "k--", label="table tilt at the grasp")
        axes[0, j].set(title=f"{task}: success (solid), reached the grasp pose (dotted)",
                       xlabel="amplitude (cm)", ylabel="% of test scenes", ylim=(-5, 105))
        axes[1, j].set(title=f"{task}: approach axis vs table normal", xlabel="amplitude (cm)",
                       ylabel="mean angle (deg)")
        axes[0, j].axvline(2.86, color="0.7", lw=0.8)
        axes[1, j].axvline(2.86, color="0.7", lw=0.8)
        axes[0, j].legend(fontsize=8)
        axes[1, j].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_fig6(results, path, amplitude=ct.PAPER_AMPLITUDE, half_period=ct.PAPER_HALF_PERIOD):
    """Fig. 6-style: for one test scene per task, the table, the object and the transferred
    grasps of TPS-RPM and TPSN-RPM in 3-D; below, the approach directions of every test scene
    on the paper's table drawn on the table's cross-section."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    tasks = list(results)
    fig = plt.figure(figsize=(6.5 * len(tasks), 8))
    for j, task in enumerate(tasks):
        res = results[task]
        shown = [m for m in ("tps-rpm", "tpsn-rpm") if m in _methods(res)]
        heads = {m: {r["scene"]: r for r in _rows(res, method=m)} for m in shown}
        on_table = [i for i, e in enumerate(res["scenes"])
                    if np.isclose(e["amplitude"], amplitude) and np.isclose(e["half_period"],
                                                                            half_period)]
        if not on_table:
            on_table = [i for i, e in enumerate(res["scenes"]) if e["amplitude"] > 0]
        # the scene with the steepest table under its grasp
        pick = max(on_table, key=lambda i: heads[shown[0]][i]["table_tilt_deg"])
        scene = ct.scene_from_record(task, res["scenes"][pick])
        ax = fig.add_subplot(2, len(tasks), j + 1, projection="3d")
        obs = cs.observe(scene)
        table = scene.table
        y0, y1 = obs.dense_points[:, 1].min() - 0.08, obs.dense_points[:, 1].max() + 0.08
        x0, x1 = obs.dense_points[:, 0].min() - 0.08, obs.dense_points[:, 0].max() + 0.08
        gx, gy = np.meshgrid(np.linspace(x0, x1, 20), np.linspace(y0, y1, 40))
        ax.plot_surface(gx, gy, table.height(gy), color="tab:green", alpha=0.25, linewidth=0)
        ax.scatter(*obs.points.T, s=8, color="tab:red" if task == "rope" else "tab:brown",
                   label="object points")
        ax.quiver(*obs.sites.T, *(0.04 * obs.normals).T, color="tab:green", lw=0.8,
                  label="normal sites and PCA normals")
        for m in shown:
            pose = np.asarray(heads[m][pick]["grasp_pose"])
            approach = pose[:3, 2]
            start = pose[:3, 3] - 0.12 * approach
            ax.quiver(*start, *(0.12 * approach), color=COLORS[m], lw=2.5,
                      arrow_length_ratio=0.15, label=f"{method_table.LABELS[m]} approach")
            corners = ct._finger_corners(pose)
            ax.scatter(*corners.T, s=4, color=COLORS[m])
        ax.set(title=f"{task}: A = {100 * table.amplitude:.2f} cm, P = "
                     f"{100 * table.half_period:.2f} cm\n(table tilt "
                     f"{heads[shown[0]][pick]['table_tilt_deg']:.0f} deg at the grasp)",
               xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
        ax.view_init(elev=12, azim=-10)
        ax.set_box_aspect((x1 - x0, y1 - y0, 0.25))
        ax.legend(fontsize=7, loc="upper left")
        # cross-section: every scene on this table
        ax2 = fig.add_subplot(2, len(tasks), len(tasks) + j + 1)
        ys = np.linspace(table.crest_y - 0.3, table.crest_y + 0.3, 300)
        ax2.plot(ys, table.height(ys), color="tab:green", lw=2, label="table (cross-section)")
        length = 0.06
        for m in shown:
            for i in on_table:
                pose = np.asarray(heads[m][i]["grasp_pose"])
                a, p = pose[:3, 2], pose[:3, 3]
                ax2.annotate("", xy=(p[1], p[2]), xytext=(p[1] - length * a[1], p[2] - length * a[2]),
                             arrowprops=dict(arrowstyle="->", color=COLORS[m], lw=1.3))
                y0 = p[1]
                ax2.plot([y0, y0 + 0.5 * length * table.normal(y0)[1]],
                         [table.height(y0), table.height(y0) + 0.5 * length * table.normal(y0)[2]],
                         color="tab:green", lw=0.8)
            ax2.plot([], [], color=COLORS[m], label=f"{method_table.LABELS[m]} approach")
        ax2.plot([], [], color="tab:green", lw=0.8, label="table normal under the grasp")
        ax2.set_xlim(ys[0], ys[-1])
        ax2.set_ylim(table.top - table.amplitude - 0.01, table.top + table.amplitude + length + 0.02)
        ax2.set_aspect("equal", adjustable="box")
        ax2.set(title=f"{task}: {len(on_table)} test scenes, A = {100 * amplitude:.2f} cm, "
                      f"P = {100 * half_period:.2f} cm (cross-section)",
                xlabel="y (m)", ylabel="z (m)")
        ax2.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def render(results, out):
    summary = summarize(results)
    _write_atomic(os.path.join(out, "summary.json"), json.dumps(_jsonable(summary),
                                                               indent=1).encode())
    text = markdown(summary)
    _write_atomic(os.path.join(out, "curved_table.md"), text.encode())
    plot_rates(summary, os.path.join(out, "success_vs_amplitude.png"))
    plot_fig6(results, os.path.join(out, "fig6_approach.png"))
    return text


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mode", default="full", choices=("full", "quick", "toy"))
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--out", default="curved_table_results")
    parser.add_argument("--from-results", action="store_true",
                        help="re-render tables and figures from saved episodes")
    parser.add_argument("--no-physics", action="store_true")
    parser.add_argument("--no-variants", action="store_true")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    results = {}
    for task in args.tasks:
        if args.from_results:
            results[task] = load_episodes(args.out, task)
            continue
        results[task] = ct.run(task, args.mode, physics=not args.no_physics,
                               variants=not args.no_variants, progress=True)
        save_episodes(results[task], args.out)
    print(render(results, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
