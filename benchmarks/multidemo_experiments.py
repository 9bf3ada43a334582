"""Trajectory-aware registration experiments (seed 001 §3.4): pick a bottle out of a box with
a distractor, and fold a towel's edge onto a tape mark.

Protocol (fixed before any run; the scene choices and the seed sentence each comes from are in
``tpsn_jax/_src/multidemo_scenes.py``):

* **Rows.** ``varied``: seed 001's test distribution (``box_pick_varied_task``,
  ``towel_fold_varied_task``): box and bottle geometry, box pose and a toy hammer that vary
  between demos and tests, every box test the document's "hammer in a corner and the bottle in
  the center of the box"; towel size and pose varying, tape marks on the table at a position
  along the towel that varies across demos; all seen by a head camera (occlusion, 700 points
  per m^2, 2 mm noise).  ``clean``: the earlier scenes (``box_pick_task``,
  ``towel_fold_task``: complete noise-free clouds of one box / towel, the tape across the
  towel), kept as a second, easier row.
* **Scenes.** K = 5 demonstrations per demo set.  Tuning: demo sets of seeds 1-4 with 4 test
  scenes each (16 per task and row).  Held out: seeds 100-109 with 5 test scenes each (50 per
  task and row); every held-out test is scored against the demo set of its own seed.
* **Methods.** ``single_demo``: the demo with the lowest bidirectional TPS-RPM cost, alone (the
  document's "single-demonstration baseline that only considers point clouds"); ``ablated``:
  the joint solve without the variance term ("dropping the sum of variances in Equation 3.3");
  ``trajectory_aware``: objective (3.3).  The ablation uses the same solver as the
  trajectory-aware row.
* **Solver options** (compared on the tuning scenes only): ``gradient`` (the earlier solver:
  Adam 3e-3 on the soft-chamfer objective from the K independent TPS-RPM registrations,
  bandwidth 0.05 -> 0.01 m, 200 steps); ``gradient_affine`` (the same objective from
  TPS-RPM's affine start, bandwidth 0.1 m -> 0.01 m, 0.1 m being TPS-RPM's initial
  sqrt(temperature), 400 steps, variance term active from the first step);
  ``joint_rpm`` (TPS-RPM's deterministic annealing, temperature 0.01 -> 1e-4 m^2 and bend
  0.1 -> 1e-4 in 20 iterations, with the exact joint M-step of (3.3) at every temperature);
  ``consensus`` (the K independent registrations, every demo refit onto the medoid of their
  warped trajectories, then 10 joint EM steps over the second half of TPS-RPM's schedule).
  Each option is run with ``var_coef`` in {0.1, 0.3, 1, 3}.
* **Choice.** The (option, ``var_coef``) with the highest trajectory-aware success averaged
  over the four tuning sets (2 tasks x 2 rows); ties go to the lower mean median error.  Only
  that setting is scored on the held-out scenes, with the earlier solver (``gradient``,
  ``var_coef = 0.3``) alongside as a reference.
* **Success.** Box: horizontal distance from the transferred grasp point (step 40) to the test
  bottle's axis under 2 cm.  Towel: distance along the test towel's axis from the transferred
  fold end point to the tape line under 2 cm.
* **Time.** Every test scene of a method runs in one ``vmap`` (one compile); compile and run
  are timed apart; the machine is named in the JSON.

Usage: ``python benchmarks/multidemo_experiments.py --stage tune|heldout|diagnose|final|all
[--out benchmarks/results/multidemo2] [--sets N] [--tests N]`` (``--sets``/``--tests`` shrink
a stage for a smoke run; ``--jobs N`` runs each (stage, row, task, held-out method) of
``heldout``/``diagnose`` as its own process, N at a time, then merges; ``final`` is
``heldout`` then ``diagnose``).  Writes ``tuning.{json,md}``, ``heldout.{json,md}``,
``diagnosis.{json,md}`` (their parts under ``parts/``) and figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

import tpsn_jax as tj
from tpsn_jax import datasets as scenes

HERE = os.path.dirname(os.path.abspath(__file__))
TOLERANCE = 0.02
N_DEMOS = 5
TUNE_SEEDS, TUNE_TESTS = tuple(range(1, 5)), 4
HELDOUT_SEEDS, HELDOUT_TESTS = tuple(range(100, 110)), 5
ROWS = ("varied", "clean")
TASKS = ("box", "towel")
OPTIONS = {
    "gradient": dict(solver="gradient"),
    "gradient_affine": dict(solver="gradient_affine", bandwidth_init=0.1, n_steps=400),
    "joint_rpm": dict(solver="joint_rpm"),
    "consensus": dict(solver="consensus"),
    # the multi-start solver: every start descended by 20 majorise-minimise iterations (the
    # bandwidth, the bending coefficient and eta are swept as traced arguments, see tune_options)
    "multistart": dict(solver="multistart", n_steps=10, n_descents=3),
}
VAR_GRID = (0.1, 0.3, 1.0, 3.0)
# the third round's grid (benchmarks/results/multidemo3/PROTOCOL.md)
TUNE3_GRID = [dict(bend_coef=b, var_coef=0.1, bandwidth_init=s) for b in (1e-4, 1e-3, 1e-2)
              for s in (0.01, 0.05)]
TUNE3_SETS = 2  # demo sets 1-2 of the tuning seeds (8 scenes per task and row)
# the function's defaults of the arguments that tune_options sweeps
DEFAULT_TRACED = dict(var_coef=0.3, bend_coef=1e-4, bandwidth_init=0.05)
REFERENCE = ("gradient", 0.3)  # the earlier solver and its default


def _generator(row, task):
    if row == "varied":
        return scenes.box_pick_varied_task if task == "box" else scenes.towel_fold_varied_task
    return scenes.box_pick_task if task == "box" else scenes.towel_fold_task


def _repad(a, size):
    """Pads clouds ``(..., n, 3)`` with their first point, or masks ``(..., n)`` with False, to
    ``size`` points."""
    axis = a.ndim - 2 if a.dtype != bool else a.ndim - 1
    extra = size - a.shape[axis]
    fill = np.zeros_like(np.take(a, [0], axis=axis)) if a.dtype == bool else np.take(a, [0],
                                                                                    axis=axis)
    return np.concatenate([a, np.repeat(fill, extra, axis=axis)], axis=axis)


def episodes(row, task, seeds, n_tests):
    """Test scenes of several demo sets, each paired with its own demos (leading axis S)."""
    parts = [_generator(row, task)(n_demos=N_DEMOS, n_tests=n_tests, seed=s) for s in seeds]
    size = max(max(p["demo_clouds"].shape[1], p["test_clouds"].shape[1]) for p in parts)
    out = dict(demo_clouds=[], demo_masks=[], demo_trajectories=[], test_clouds=[],
               test_masks=[], target=[], frame=[], demo_target=[], demo_frame=[],
               demo_length=[], test_length=[])
    for p in parts:
        s = len(p["test_clouds"])
        rep = lambda a: np.repeat(a[None], s, axis=0)
        for key in ("demo_clouds", "demo_masks"):
            out[key].append(rep(_repad(p[key], size)))
        out["demo_trajectories"].append(rep(p["demo_trajectories"]))
        for key in ("test_clouds", "test_masks"):
            out[key].append(_repad(p[key], size))
        k = len(p["demo_clouds"])
        if task == "box":
            out["target"].append(p["test_bottles"])
            out["frame"].append(np.zeros((s, 3)))
            out["demo_target"].append(rep(p["demo_bottles"]))
            out["demo_frame"].append(np.zeros((s, k, 3)))
            out["demo_length"].append(np.zeros((s, k)))
            out["test_length"].append(np.zeros(s))
        else:
            varied = row == "varied"
            out["target"].append(p["test_tapes"])
            out["frame"].append(p["test_frames"] if varied else np.zeros((s, 3)))
            out["demo_target"].append(rep(p["demo_tapes"]))
            out["demo_frame"].append(rep(p["demo_frames"] if varied else np.zeros((k, 3))))
            out["demo_length"].append(rep(p["demo_towels"][:, 0] if varied
                                          else np.full(k, scenes.TOWEL[0])))
            out["test_length"].append(p["test_towels"][:, 0] if varied
                                      else np.full(s, scenes.TOWEL[0]))
    ep = {k: np.concatenate(v) for k, v in out.items()}
    ep["grasp_step"] = parts[0].get("grasp_step")
    ep["row"], ep["task"] = row, task
    return ep


def errors(ep, mean_std):
    """Per-scene error (m) of transferred trajectories ``(S, T, 3)``."""
    if ep["task"] == "box":
        return np.linalg.norm(mean_std[:, ep["grasp_step"], :2] - ep["target"], axis=1)
    end = mean_std[:, -1]
    along = np.array([scenes.along_towel(e, f) for e, f in zip(end, ep["frame"])])
    return np.abs(along - ep["target"])


def run_method(ep, mode, option, var_values, figure_data=False, extra=None):
    """Runs one method on every scene of ``ep``, once per ``var_coef`` in ``var_values``.

    ``var_values`` entries may also be dicts of traced keyword arguments (``var_coef``,
    ``bend_coef``, ``bandwidth_init``; one compilation for all).  ``extra``: also return the
    objective fields of the result.

    Returns:
      list (one per var value) of ``(mean_trajectories (S, T, 3), extra)`` and the timing dict.
    """
    f32 = lambda a: np.asarray(a, np.float32)
    opts = dict(OPTIONS[option])
    configs = [v if isinstance(v, dict) else dict(var_coef=v) for v in var_values]
    keys = sorted({k for c in configs for k in c})
    for k in keys:
        opts.pop(k, None)

    def one(dc, dm, dq, tc, tm, traced):
        res = tj.trajectory_aware_registration(dc, dq, tc, demo_cloud_masks=dm, test_mask=tm,
                                               mode=mode, **traced, **opts)
        out = (res.mean_trajectory,)
        if figure_data:
            out += (res.warped_trajectories, jax.vmap(lambda f, x: f(x))(res.warps, dc))
        if extra:
            out += (res.objective, res.start_objectives, res.descent_objectives,
                    res.warped_trajectories)
        return out

    fn = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None)))
    args = (f32(ep["demo_clouds"]), ep["demo_masks"], f32(ep["demo_trajectories"]),
            f32(ep["test_clouds"]), ep["test_masks"])
    traced_of = lambda c: {k: np.float32(c.get(k, DEFAULT_TRACED[k])) for k in keys}
    t0 = time.perf_counter()
    compiled = fn.lower(*args, traced_of(configs[0])).compile()
    compile_s = time.perf_counter() - t0
    outs, run_s = [], []
    for v in configs:
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args, traced_of(v)))
        run_s.append(time.perf_counter() - t0)
        outs.append(tuple(np.asarray(o) for o in out))
    n = len(ep["test_clouds"])
    return outs, dict(compile_s=compile_s, run_s=run_s,
                      per_scene_ms=[1e3 * r / n for r in run_s])


def _timing(timing, i=0):
    return dict(compile_s=timing["compile_s"], run_s=timing["run_s"][i],
                per_scene_ms=timing["per_scene_ms"][i])


def summary(err):
    return dict(scenes=int(len(err)), successes=int(np.sum(err < TOLERANCE)),
                success_rate=float(np.mean(err < TOLERANCE)), error_mean=float(err.mean()),
                error_std=float(err.std()), error_median=float(np.median(err)),
                error_p90=float(np.quantile(err, 0.9)), error_max=float(err.max()))


def machine():
    dev = jax.devices()[0]
    return dict(platform=dev.platform, device_kind=dev.device_kind, cpu=platform.machine(),
                cpu_count=os.cpu_count(), jax=jax.__version__, demos=N_DEMOS)


def _write(path, text):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _log(msg):
    print(time.strftime("%H:%M:%S"), msg, flush=True)


def tune(out_dir, seeds, n_tests):
    rows = []
    for row in ROWS:
        for task in TASKS:
            ep = episodes(row, task, seeds, n_tests)
            outs, timing = run_method(ep, "single_demo", "gradient", [0.0])
            err = errors(ep, outs[0][0])
            rows.append(dict(row=row, task=task, option="-", method="single_demo", var_coef=None,
                             errors=err.tolist(), **summary(err), **_timing(timing)))
            _log(f"tune {row} {task} single_demo {rows[-1]['success_rate']:.2f}")
            for option in OPTIONS:
                outs, timing = run_method(ep, "ablated", option, [0.0])
                err = errors(ep, outs[0][0])
                rows.append(dict(row=row, task=task, option=option, method="ablated",
                                 var_coef=None, errors=err.tolist(), **summary(err),
                                 **_timing(timing)))
                outs, timing = run_method(ep, "trajectory_aware", option, VAR_GRID)
                for i, v in enumerate(VAR_GRID):
                    err = errors(ep, outs[i][0])
                    rows.append(dict(row=row, task=task, option=option,
                                     method="trajectory_aware", var_coef=v, errors=err.tolist(),
                                     **summary(err), **_timing(timing, i)))
                _log(f"tune {row} {task} {option} ablated {rows[-len(VAR_GRID) - 1]['success_rate']:.2f}"
                     f" aware {[r['success_rate'] for r in rows[-len(VAR_GRID):]]}")
    # the choice: mean trajectory-aware success over the four (row, task) sets
    scores = {}
    for option in OPTIONS:
        for v in VAR_GRID:
            sel = [r for r in rows if r["option"] == option and r["var_coef"] == v]
            scores[(option, v)] = (np.mean([r["success_rate"] for r in sel]),
                                   -np.mean([r["error_median"] for r in sel]))
    choice = max(scores, key=lambda k: scores[k])
    result = dict(machine=machine(), seeds=list(seeds), tests_per_set=n_tests, rows=rows,
                  scores=[dict(option=o, var_coef=v, mean_success=s[0], mean_median_error=-s[1])
                          for (o, v), s in scores.items()],
                  choice=dict(option=choice[0], var_coef=choice[1]))
    _write(os.path.join(out_dir, "tuning.json"), json.dumps(result, indent=1))
    _write(os.path.join(out_dir, "tuning.md"), tuning_table(result))
    print(tuning_table(result))
    return result


def _config_label(c):
    return ", ".join(f"{k} {c[k]:g}" for k in sorted(c))


def tune_options(out_dir, seeds, n_tests, options, configs, pairs=None, tag="tuning3"):
    """The solver-option comparison of :func:`tune` restricted to ``options`` x ``configs``
    (dicts of ``var_coef``, ``bend_coef``, ``bandwidth_init``; one compilation per option and
    (row, task)), with the single demo alongside, one part file per (row, task) under
    ``parts/`` so that a stopped run keeps what it finished, merged into ``<tag>.{json,md}``;
    the choice is made as in :func:`tune` (mean trajectory-aware success over the four tuning
    sets, ties to the lower mean median error)."""
    os.makedirs(os.path.join(out_dir, "parts"), exist_ok=True)
    for row, task in (pairs or _pairs()):
        path = _part_path(out_dir, tag, row, task)
        if os.path.exists(path):
            continue
        rows = []
        ep = episodes(row, task, seeds, n_tests)
        outs, timing = run_method(ep, "single_demo", "gradient", [0.0])
        err = errors(ep, outs[0][0])
        rows.append(dict(row=row, task=task, option="-", method="single_demo", config=None,
                         errors=err.tolist(), **summary(err), **_timing(timing)))
        for option in options:
            outs, timing = run_method(ep, "trajectory_aware", option, configs, extra=True)
            for i, c in enumerate(configs):
                err = errors(ep, outs[i][0])
                rows.append(dict(row=row, task=task, option=option, method="trajectory_aware",
                                 config=c, errors=err.tolist(),
                                 objective=outs[i][1].tolist(),
                                 start_objectives=outs[i][2].tolist(),
                                 descent_objectives=outs[i][3].tolist(), **summary(err),
                                 **_timing(timing, i)))
                _log(f"{tag} {row} {task} {option} {_config_label(c)}: "
                     f"{rows[-1]['successes']}/{rows[-1]['scenes']} "
                     f"(single demo {rows[0]['successes']}/{rows[0]['scenes']})")
        _write(path, json.dumps(dict(machine=machine(), rows=rows)))
    rows = []
    for row, task in _pairs():
        path = _part_path(out_dir, tag, row, task)
        if os.path.exists(path):
            with open(path) as fh:
                rows += json.load(fh)["rows"]
    scores = {}
    for option in options:
        for c in configs:
            sel = [r for r in rows if r["option"] == option and r["config"] == c]
            if len(sel) == len(_pairs()):
                scores[(option, _config_label(c))] = (
                    np.mean([r["success_rate"] for r in sel]),
                    -np.mean([r["error_median"] for r in sel]), c)
    choice = max(scores, key=lambda k: scores[k][:2]) if scores else None
    result = dict(machine=machine(), seeds=list(seeds), tests_per_set=n_tests, rows=rows,
                  scores=[dict(option=o, config=sc[2], mean_success=sc[0],
                               mean_median_error=-sc[1]) for (o, _), sc in scores.items()],
                  choice=None if choice is None else dict(option=choice[0],
                                                          config=scores[choice][2]))
    _write(os.path.join(out_dir, f"{tag}.json"), json.dumps(result, indent=1))
    lines = ["| row | task | option | method | config | success | error median (cm) | "
             "p90 (cm) | ms / scene |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = "-" if r["config"] is None else _config_label(r["config"])
        lines.append(f"| {r['row']} | {r['task']} | {r['option']} | {r['method']} | {c} | "
                     f"{r['successes']}/{r['scenes']} | {r['error_median'] * 100:.2f} | "
                     f"{r['error_p90'] * 100:.2f} | {r['per_scene_ms']:.0f} |")
    lines += ["", "| option | config | mean success | mean median error (cm) |", "|---|---|---|---|"]
    for sc in result["scores"]:
        lines.append(f"| {sc['option']} | {_config_label(sc['config'])} | "
                     f"{sc['mean_success'] * 100:.0f} % | {sc['mean_median_error'] * 100:.2f} |")
    if choice is not None:
        lines += ["", f"Chosen: {choice[0]}, {choice[1]}."]
    _write(os.path.join(out_dir, f"{tag}.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def tuning_table(result):
    lines = ["| row | task | option | method | var_coef | success | error median (cm) | "
             "p90 (cm) | ms / scene |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        v = "-" if r["var_coef"] is None else f"{r['var_coef']:g}"
        lines.append(f"| {r['row']} | {r['task']} | {r['option']} | {r['method']} | {v} | "
                     f"{r['successes']}/{r['scenes']} | {r['error_median'] * 100:.2f} | "
                     f"{r['error_p90'] * 100:.2f} | {r['per_scene_ms']:.0f} |")
    lines += ["", "Mean trajectory-aware success over the four tuning sets:", "",
              "| option | " + " | ".join(f"var_coef {v:g}" for v in VAR_GRID) + " |",
              "|---|" + "---|" * len(VAR_GRID)]
    for option in OPTIONS:
        cells = [next(s for s in result["scores"] if s["option"] == option and s["var_coef"] == v)
                 for v in VAR_GRID]
        lines.append(f"| {option} | " + " | ".join(
            f"{c['mean_success'] * 100:.0f} % ({c['mean_median_error'] * 100:.1f} cm)"
            for c in cells) + " |")
    c = result["choice"]
    lines += ["", f"Chosen: {c['option']}, var_coef = {c['var_coef']:g}."]
    return "\n".join(lines) + "\n"


def _pairs(only=None):
    """The (row, task) pairs of a stage, in table order; ``only``: a subset of them."""
    pairs = [(r, t) for r in ROWS for t in TASKS]
    if only:
        bad = [p for p in only if p not in pairs]
        if bad:
            raise ValueError(f"only: unknown (row, task) pairs {bad}; expected some of {pairs}")
        pairs = [p for p in pairs if p in only]
    return pairs


def _part_path(out_dir, stage, row, task, index=None):
    tail = "" if index is None else f"_{index}"
    return os.path.join(out_dir, "parts", f"{stage}_{row}_{task}{tail}.json")


def heldout_methods(option, var_coef):
    """``(label, mode, solver option, var_coef)`` of every held-out method, in table order."""
    methods = [("single_demo", "single_demo", "gradient", 0.0), ("ablated", "ablated", option, 0.0),
               ("trajectory_aware", "trajectory_aware", option, var_coef)]
    ref_option, ref_var = REFERENCE
    if (ref_option, ref_var) != (option, var_coef):
        if ref_option != option:
            methods.append(("ablated (earlier solver)", "ablated", ref_option, 0.0))
        methods.append(("trajectory_aware (earlier solver)", "trajectory_aware", ref_option,
                        ref_var))
    return methods


def heldout(out_dir, seeds, n_tests, option, var_coef, pairs=None, method_indices=None,
            merge=True):
    """Scores the methods of :func:`heldout_methods` (those of ``method_indices``, default all)
    on the held-out scenes of every (row, task) in ``pairs`` (default all), writing one part file
    per (row, task, method) (``parts/heldout_<row>_<task>_<i>.json``, with the first scene's
    warps for the figure); ``merge``: then combines every part present into
    ``heldout.{json,md}`` and the figures."""
    methods = heldout_methods(option, var_coef)
    indices = range(len(methods)) if method_indices is None else method_indices
    os.makedirs(os.path.join(out_dir, "parts"), exist_ok=True)
    for row, task in (pairs or _pairs()):
        ep = episodes(row, task, seeds, n_tests)
        for i in indices:
            label, mode, opt, v = methods[i]
            outs, timing = run_method(ep, mode, opt, [v], figure_data=True)
            mean, warped, warped_clouds = outs[0]
            err = errors(ep, mean)
            result = dict(row=row, task=task, method=label, option=opt if mode != "single_demo"
                          else "-", var_coef=v if mode == "trajectory_aware" else None,
                          errors=err.tolist(), **summary(err), **_timing(timing))
            part = dict(machine=machine(), seeds=list(seeds), tests_per_set=n_tests,
                        choice=dict(option=option, var_coef=var_coef), row=result,
                        figure=dict(mean=mean[0].tolist(), warped=warped[0].tolist(),
                                    warped_clouds=warped_clouds[0].tolist(),
                                    demo_masks=ep["demo_masks"][0].tolist(),
                                    test_cloud=ep["test_clouds"][0].tolist(),
                                    test_mask=ep["test_masks"][0].tolist()))
            _write(_part_path(out_dir, "heldout", row, task, i), json.dumps(part))
            _log(f"heldout {row} {task} {label}: {result['successes']}/{result['scenes']}")
    return merge_heldout(out_dir) if merge else None


def merge_heldout(out_dir, jobs=1):
    """Combines the part files of :func:`heldout` present in ``out_dir`` (table order) into
    ``heldout.{json,md}``, a scene figure per (row, task) and the error-distribution figure;
    ``jobs``: how many stage processes shared the machine while the parts were timed."""
    parts = {}
    for row, task in _pairs():
        for i in range(len(heldout_methods("-", 0.0))):  # (the most methods there can be)
            path = _part_path(out_dir, "heldout", row, task, i)
            if os.path.exists(path):
                with open(path) as fh:
                    parts.setdefault((row, task), []).append(json.load(fh))
    if not parts:
        raise FileNotFoundError(f"no held-out part files under {out_dir}/parts")
    first = next(iter(parts.values()))[0]
    last = next(iter(parts.values()))[-1]  # (the trajectory-aware row's part holds the choice)
    result = dict(machine=first["machine"], seeds=first["seeds"],
                  tests_per_set=first["tests_per_set"], choice=last["choice"],
                  rows=[p["row"] for ps in parts.values() for p in ps],
                  machines=sorted({json.dumps(p["machine"], sort_keys=True)
                                   for ps in parts.values() for p in ps}),
                  concurrent_jobs=jobs)
    _write(os.path.join(out_dir, "heldout.json"), json.dumps(result, indent=1))
    _write(os.path.join(out_dir, "heldout.md"), heldout_table(result) + "\n" +
           paired_table(result))
    for (row, task), ps in parts.items():
        fig = ps[0]["figure"]
        ep = dict(row=row, task=task, demo_masks=np.asarray(fig["demo_masks"])[None],
                  test_clouds=np.asarray(fig["test_cloud"])[None],
                  test_masks=np.asarray(fig["test_mask"])[None])
        outputs = {p["row"]["method"]: tuple(np.asarray(p["figure"][k])[None] for k in (
            "mean", "warped", "warped_clouds")) + (np.asarray(p["row"]["errors"]),)
            for p in ps}
        scene_figure(ep, outputs, os.path.join(out_dir, f"heldout_{row}_{task}.png"))
    cdf_figure(result["rows"], os.path.join(out_dir, "heldout_error_cdf.png"))
    print(heldout_table(result))
    print(paired_table(result))
    return result


def heldout_table(result):
    lines = ["| row | task | method | solver | success (< 2 cm) | error mean (cm) | std | median | "
             "p90 | max | compile s | ms / scene |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['row']} | {r['task']} | {r['method']} | {r['option']} | "
                     f"{r['successes']}/{r['scenes']} ({r['success_rate'] * 100:.0f} %) | "
                     f"{r['error_mean'] * 100:.2f} | {r['error_std'] * 100:.2f} | "
                     f"{r['error_median'] * 100:.2f} | {r['error_p90'] * 100:.2f} | "
                     f"{r['error_max'] * 100:.1f} | {r['compile_s']:.1f} | "
                     f"{r['per_scene_ms']:.0f} |")
    return "\n".join(lines) + "\n"


def _mcnemar(b, c):
    """Exact two-sided McNemar p-value for ``b`` and ``c`` discordant pairs."""
    from math import comb

    n = b + c
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * sum(comb(n, i) for i in range(min(b, c) + 1)) / 2.0 ** n)


def paired_table(result):
    """Trajectory-aware against each other method on the same scenes: the scenes only one of
    the two solves, and the exact McNemar p-value."""
    rows = {(r["row"], r["task"], r["method"]): r for r in result["rows"]}
    lines = ["| row | task | trajectory-aware vs | only trajectory-aware within 2 cm | only the "
             "other | McNemar p |", "|---|---|---|---|---|---|"]
    for row, task in _pairs():
        ta = rows.get((row, task, "trajectory_aware"))
        for other in ("single_demo", "ablated"):
            o = rows.get((row, task, other))
            if ta is None or o is None:
                continue
            a = np.asarray(ta["errors"]) < TOLERANCE
            b = np.asarray(o["errors"]) < TOLERANCE
            only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
            lines.append(f"| {row} | {task} | {other} | {only_a} | {only_b} | "
                         f"{_mcnemar(only_a, only_b):.2g} |")
    return "\n".join(lines) + "\n"


def scene_figure(ep, outputs, path, scene=0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    view = (0, 1) if ep["task"] == "box" else (0, 2)
    labels = ("x [m]", "y [m]") if ep["task"] == "box" else ("x [m]", "z [m]")
    names = [m for m in ("single_demo", "ablated", "trajectory_aware") if m in outputs]
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 5.5))
    colors = plt.cm.tab10(np.arange(10))
    test = ep["test_clouds"][scene][ep["test_masks"][scene]]
    for ax, name in zip(np.atleast_1d(axes), names):
        mean, warped, warped_clouds, err = outputs[name]
        for k in range(warped.shape[1]):
            wc = warped_clouds[scene, k][ep["demo_masks"][scene, k]]
            ax.scatter(wc[:, view[0]], wc[:, view[1]], s=5, color=colors[k + 1], alpha=0.35)
            ax.plot(warped[scene, k, :, view[0]], warped[scene, k, :, view[1]], color=colors[k + 1],
                    lw=1)
        ax.scatter(test[:, view[0]], test[:, view[1]], s=9, color="tab:blue", label="test cloud")
        ax.plot(mean[scene, :, view[0]], mean[scene, :, view[1]], color="tab:blue", lw=3,
                label="transferred trajectory")
        ax.set_title(f"{ep['row']} {ep['task']}, {name}: error {err[scene] * 100:.1f} cm\n"
                     f"(all held-out scenes: {np.sum(err < TOLERANCE)}/{len(err)} within 2 cm)")
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_aspect("equal")
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)


def cdf_figure(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    fig, axes = plt.subplots(1, 4, figsize=(20, 4.5), sharey=True)
    for ax, (row, task) in zip(axes, [(r, t) for r in ROWS for t in TASKS]):
        for r in rows:
            if (r["row"], r["task"]) != (row, task):
                continue
            e = np.sort(np.asarray(r["errors"])) * 100
            color = {"single_demo": "tab:blue", "ablated": "tab:orange",
                     "trajectory_aware": "tab:green", "ablated (earlier solver)": "tab:red",
                     "trajectory_aware (earlier solver)": "tab:purple"}.get(r["method"])
            ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", label=r["method"],
                    color=color)
        ax.axvline(TOLERANCE * 100, color="k", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_xlabel("error [cm]")
        ax.set_title(f"{row} {task}")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="lower right")
    axes[0].set_ylabel("fraction of held-out scenes")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)


def oracle_trajectories(ep, aligned_sktd):
    """The "right" transfer of every aligned demo trajectory into its test scene, averaged over
    the demos: box, translated by the bottle's displacement; towel, the demo's along-towel
    coordinate mapped affinely so that its right edge and tape go to the test towel's, in the
    test towel's frame.  ``(S, T, 3)``."""
    if ep["task"] == "box":
        shift = ep["target"][:, None, :] - ep["demo_target"]
        moved = aligned_sktd.copy()
        moved[..., :2] += shift[:, :, None, :]
        return moved.mean(axis=1)

    def frame_coords(p, frame):
        x0, y0, yaw = frame
        c, s_ = np.cos(yaw), np.sin(yaw)
        dx, dy = p[..., 0] - x0, p[..., 1] - y0
        return dx * c + dy * s_, -dx * s_ + dy * c

    out = np.zeros(aligned_sktd.shape[:1] + aligned_sktd.shape[2:])
    for s in range(len(aligned_sktd)):
        x0, y0, yaw = ep["frame"][s]
        c, s_ = np.cos(yaw), np.sin(yaw)
        moved = []
        for k in range(aligned_sktd.shape[1]):
            u, v = frame_coords(aligned_sktd[s, k], ep["demo_frame"][s, k])
            big_l, a = ep["demo_length"][s, k], ep["demo_target"][s, k]
            big_lt, at = ep["test_length"][s], ep["target"][s]
            u2 = at + (u - a) * (big_lt - at) / (big_l - a)
            moved.append(np.stack([x0 + u2 * c - v * s_, y0 + u2 * s_ + v * c,
                                   aligned_sktd[s, k, :, 2]], -1))
        out[s] = np.mean(moved, axis=0)
    return out


def diagnose(out_dir, seeds, n_tests, option, var_coef, anchor_coef=10.0, polish_steps=200,
             pairs=None, merge=True):
    """Is the right answer a better minimum of objective (3.3) than the one the solver finds?

    For every scene: A = the chosen solver's trajectory-aware solution; B = the same objective
    solved with the variance term replaced by ``anchor_coef * sum_t w_t mean_k |f^k(q^k_t) -
    c*_t|^2`` (``c*`` the oracle trajectory of :func:`oracle_trajectories`), then the anchor
    released.  Both are then polished for ``polish_steps`` Adam steps on (3.3) at the final
    bandwidth and compared by their objective value and error.  Only for the optax solvers.
    """
    import jax.numpy as jnp
    import optax

    from tpsn_jax._src import anneal, multidemo
    from tpsn_jax._src.linalg import loglinspace

    opts = dict(OPTIONS[option])
    if opts["solver"] not in ("gradient", "gradient_affine"):
        raise ValueError("the diagnosis needs an optax solver")
    s_init, s_final = opts.get("bandwidth_init", 0.05), 0.01
    n_steps = opts.get("n_steps", 200)
    os.makedirs(os.path.join(out_dir, "parts"), exist_ok=True)
    for row, task in (pairs or _pairs()):
        rows = []
        ep = episodes(row, task, seeds, n_tests)
        f32 = lambda a: np.asarray(a, np.float32)

        def one(dc, dm, dq, tc, tm, c_star):
            res = tj.trajectory_aware_registration(dc, dq, tc, demo_cloud_masks=dm,
                                                   test_mask=tm, var_coef=var_coef, **opts)
            params = multidemo.MultiDemoParams(*(jnp.float32(v) for v in (
                1.0, 1e-4, var_coef, s_init, s_final, 0.1)))
            terms, _ = multidemo.make_objective(dc, dm, res.aligned_trajectories, res.weights,
                                                tc, tm, params, "trajectory_aware",
                                                "soft_chamfer")

            def objective(theta, s):
                reg, bend, var, warped = terms(theta, s)
                return reg + bend + var

            def anchored(theta, s):
                reg, bend, _, warped = terms(theta, s)
                dev = warped - c_star[None]
                pull = jnp.sum(res.weights * jnp.mean(jnp.sum(dev * dev, -1), axis=0))
                return reg + bend + anchor_coef * pull

            def descend(fn, theta, schedule):
                tx = optax.adam(3e-3)

                def step(carry, s):
                    th, st = carry
                    g = jax.grad(fn)(th, s)
                    up, st = tx.update(g, st, th)
                    return (optax.apply_updates(th, up), st), None

                (th, _), _ = jax.lax.scan(step, (theta, tx.init(theta)), schedule)
                return th

            theta_a = (res.warps.w_nd, res.warps.aff_Dd)
            if opts["solver"] == "gradient_affine":
                def affine_start(x, xm):
                    sc, tr = anneal.median_scale_init(x, tc, xm, tm)
                    return jnp.concatenate([tr[None, :], jnp.diag(sc)], axis=0)
                theta0 = (jnp.zeros_like(dc), jax.vmap(affine_start)(dc, dm))
            else:
                theta0 = theta_a  # (the gradient solver's own start is not returned)
            sched = loglinspace(jnp.float32(s_init), jnp.float32(s_final), n_steps)
            fine = jnp.full((polish_steps,), s_final, jnp.float32)
            theta_anchor = descend(anchored, theta0, sched)
            theta_b = descend(objective, theta_anchor, fine)
            theta_a = descend(objective, theta_a, fine)
            out = [jnp.mean(terms(theta_anchor, s_final)[3], axis=0)]
            for th in (theta_a, theta_b):
                _, _, _, warped = terms(th, s_final)
                out += [objective(th, s_final), jnp.mean(warped, axis=0)]
            return tuple(out)

        probe = jax.jit(jax.vmap(lambda dc, dm, dq, tc, tm: tj.trajectory_aware_registration(
            dc, dq, tc, demo_cloud_masks=dm, test_mask=tm, mode="single_demo",
            n_steps=1).aligned_trajectories))
        aligned = np.asarray(probe(f32(ep["demo_clouds"]), ep["demo_masks"],
                                   f32(ep["demo_trajectories"]), f32(ep["test_clouds"]),
                                   ep["test_masks"]))
        c_star = oracle_trajectories(ep, aligned)
        t0 = time.perf_counter()
        mean_anchor, j_a, mean_a, j_b, mean_b = (np.asarray(o) for o in jax.jit(jax.vmap(one))(
            f32(ep["demo_clouds"]), ep["demo_masks"], f32(ep["demo_trajectories"]),
            f32(ep["test_clouds"]), ep["test_masks"], f32(c_star)))
        err_a, err_b = errors(ep, mean_a), errors(ep, mean_b)
        err_star = errors(ep, c_star)
        err_anchor = errors(ep, mean_anchor)
        rows.append(dict(row=row, task=task, scenes=len(err_a), oracle_error_max=float(
            err_star.max()), success_a=int(np.sum(err_a < TOLERANCE)),
            success_b=int(np.sum(err_b < TOLERANCE)),
            success_anchored=int(np.sum(err_anchor < TOLERANCE)),
            b_lower=int(np.sum(j_b < j_a)),
            b_lower_among_a_failures=int(np.sum((j_b < j_a) & (err_a >= TOLERANCE))),
            a_failures=int(np.sum(err_a >= TOLERANCE)),
            objective_a=j_a.tolist(), objective_b=j_b.tolist(), errors_a=err_a.tolist(),
            errors_b=err_b.tolist(), errors_anchored=err_anchor.tolist(),
            seconds=time.perf_counter() - t0))
        _log(f"diagnose {row} {task}: A {rows[-1]['success_a']}/{len(err_a)}, "
             f"B {rows[-1]['success_b']}/{len(err_a)}, J_B < J_A in {rows[-1]['b_lower']}")
        part = dict(machine=machine(), seeds=list(seeds), tests_per_set=n_tests,
                    choice=dict(option=option, var_coef=var_coef), anchor_coef=anchor_coef,
                    polish_steps=polish_steps, rows=rows)
        _write(_part_path(out_dir, "diagnosis", row, task), json.dumps(part, indent=1))
    return merge_diagnosis(out_dir) if merge else None


def merge_diagnosis(out_dir):
    """Combines the part files of :func:`diagnose` into ``diagnosis.{json,md}``."""
    parts = []
    for row, task in _pairs():
        path = _part_path(out_dir, "diagnosis", row, task)
        if os.path.exists(path):
            with open(path) as fh:
                parts.append(json.load(fh))
    if not parts:
        raise FileNotFoundError(f"no diagnosis part files under {out_dir}/parts")
    result = dict(parts[0])
    result["rows"] = [r for p in parts for r in p["rows"]]
    rows = result["rows"]
    _write(os.path.join(out_dir, "diagnosis.json"), json.dumps(result, indent=1))
    lines = ["| row | task | scenes | A (solver) within 2 cm | anchored within 2 cm | B (anchor "
             "released) within 2 cm | J(B) < J(A) | of A's failures: J(B) < J(A) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['row']} | {r['task']} | {r['scenes']} | {r['success_a']} | "
                     f"{r['success_anchored']} | {r['success_b']} | {r['b_lower']} | "
                     f"{r['b_lower_among_a_failures']} of {r['a_failures']} |")
    _write(os.path.join(out_dir, "diagnosis.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


ROUND3_OPTION = "multistart"


def round3_methods(config):
    """``(label, mode, solver option, config)`` of the third round's held-out methods."""
    return [("single_demo", "single_demo", "gradient", {}),
            ("ablated", "ablated", ROUND3_OPTION, config),
            ("trajectory_aware", "trajectory_aware", ROUND3_OPTION, config)]


def heldout3(out_dir, seeds, n_tests, config, pairs=None, method_indices=None, merge=True):
    """The held-out scoring of the third round (:func:`round3_methods`; part files and merge as
    :func:`heldout`, with each result's objective fields)."""
    methods = round3_methods(config)
    indices = range(len(methods)) if method_indices is None else method_indices
    os.makedirs(os.path.join(out_dir, "parts"), exist_ok=True)
    for row, task in (pairs or _pairs()):
        ep = episodes(row, task, seeds, n_tests)
        for i in indices:
            label, mode, opt, cfg = methods[i]
            path = _part_path(out_dir, "heldout", row, task, i)
            if os.path.exists(path):
                continue
            multistart = opt == ROUND3_OPTION
            outs, timing = run_method(ep, mode, opt, [cfg] if cfg else [0.0], figure_data=True,
                                      extra=multistart)
            mean, warped, warped_clouds = outs[0][:3]
            err = errors(ep, mean)
            result = dict(row=row, task=task, method=label,
                          option=opt if mode != "single_demo" else "-",
                          var_coef=cfg.get("var_coef") if mode == "trajectory_aware" else None,
                          config=cfg or None, errors=err.tolist(), **summary(err),
                          **_timing(timing))
            if multistart:
                result.update(objective=outs[0][3].tolist(), start_objectives=outs[0][4].tolist(),
                              descent_objectives=outs[0][5].tolist())
            part = dict(machine=machine(), seeds=list(seeds), tests_per_set=n_tests,
                        choice=dict(option=ROUND3_OPTION, config=config), row=result,
                        figure=dict(mean=mean[0].tolist(), warped=warped[0].tolist(),
                                    warped_clouds=warped_clouds[0].tolist(),
                                    demo_masks=ep["demo_masks"][0].tolist(),
                                    test_cloud=ep["test_clouds"][0].tolist(),
                                    test_mask=ep["test_masks"][0].tolist()))
            _write(path, json.dumps(part))
            _log(f"heldout3 {row} {task} {label}: {result['successes']}/{result['scenes']}")
    return merge_heldout(out_dir) if merge else None


def diagnose3(out_dir, seeds, n_tests, config, pairs=None, pull=100.0, merge=True):
    """Does the multi-start solver return the minimum of (3.3), and where it fails, which term
    makes the wrong transfer cheaper?

    For every tuning scene: A = the solver's result; B = every demo refit onto the right
    transfer (:func:`oracle_trajectories`) with the trajectory rows of (3.3) weighted ``pull``
    times, then released: the same majorise-minimise descent on (3.3) itself.  Both are scored
    by the error and by (3.3)'s terms (registration, bending with the rotation term, variance)
    at the final bandwidth."""
    import jax.numpy as jnp

    from tpsn_jax._src import anneal, multidemo
    from tpsn_jax._src.linalg import loglinspace

    opts = dict(OPTIONS[ROUND3_OPTION], **config)
    f32 = lambda a: np.asarray(a, np.float32)
    os.makedirs(os.path.join(out_dir, "parts"), exist_ok=True)
    for row, task in (pairs or _pairs()):
        ep = episodes(row, task, seeds, n_tests)

        def one(dc, dm, dq, tc, tm, c_star):
            res = tj.trajectory_aware_registration(dc, dq, tc, demo_cloud_masks=dm, test_mask=tm,
                                                   **opts)
            _, y_md, _, tmask, rpm, _ = anneal.validate_rpm_args(
                dc[0], tc, None, tm, 20, 1, 0.1, 1e-4, 0.01, 1e-4, None, 0.1, 1e-2, 10)
            params = multidemo.MultiDemoParams(*(jnp.float32(v) for v in (
                1.0, opts["bend_coef"], opts["var_coef"], opts["bandwidth_init"], 0.01, 0.1)))
            aligned, w_t = res.aligned_trajectories, res.weights

            def init_one(x, xm):
                r = anneal.tps_rpm_core(x, y_md, xm, tmask, rpm, None, n_iter=20, em_iter=1,
                                        sinkhorn_iters=10, bidirectional=True)
                return r.corr

            corr0 = jax.vmap(init_one)(dc, dm)
            terms, weights_of = multidemo.make_objective(
                dc, dm, aligned, w_t, y_md, tmask, params, "trajectory_aware", "soft_chamfer",
                per_demo=True, rot_d=rpm.rot_d)
            targ0, wt0 = jax.vmap(anneal.forward_targets, in_axes=(0, None, 0))(corr0, y_md, dm)
            tw = params.var_coef * w_t / dc.shape[0]
            w_b, aff_b = multidemo.consensus_refit(dc, dm, aligned, targ0, wt0,
                                                   jnp.broadcast_to(pull * tw, aligned.shape[:2]),
                                                   params.bend_coef, c_star[None], rpm.rot_d)
            anchored = (weights_of(w_b[0]), aff_b[0])
            sched = loglinspace(params.bandwidth_final, params.bandwidth_final, opts["n_steps"])
            theta_b, _ = multidemo.mm_descent(dc, dm, aligned, w_t, y_md, tmask, params,
                                              lambda th, s: terms(th, s)[:3], weights_of,
                                              anchored, sched, use_var=True, rot_d=rpm.rot_d)
            out = []
            for th in ((res.warps.w_nd, res.warps.aff_Dd), anchored, theta_b):
                reg, bend, var, warped = terms(th, params.bandwidth_final)
                out += [jnp.sum(reg), jnp.sum(bend), var, jnp.mean(warped, axis=0)]
            return tuple(out) + (res.objective,)

        probe = jax.jit(jax.vmap(lambda dc, dm, dq, tc, tm: tj.trajectory_aware_registration(
            dc, dq, tc, demo_cloud_masks=dm, test_mask=tm, mode="single_demo",
            n_steps=1).aligned_trajectories))
        aligned = np.asarray(probe(f32(ep["demo_clouds"]), ep["demo_masks"],
                                   f32(ep["demo_trajectories"]), f32(ep["test_clouds"]),
                                   ep["test_masks"]))
        c_star = oracle_trajectories(ep, aligned)
        t0 = time.perf_counter()
        outs = [np.asarray(o) for o in jax.jit(jax.vmap(one))(
            f32(ep["demo_clouds"]), ep["demo_masks"], f32(ep["demo_trajectories"]),
            f32(ep["test_clouds"]), ep["test_masks"], f32(c_star))]
        (reg_a, bend_a, var_a, mean_a, reg_n, bend_n, var_n, mean_n, reg_b, bend_b, var_b,
         mean_b, j_reported) = outs
        j_a, j_b = reg_a + bend_a + var_a, reg_b + bend_b + var_b
        err_a, err_b, err_n = errors(ep, mean_a), errors(ep, mean_b), errors(ep, mean_n)
        fail_a = err_a >= TOLERANCE
        row_out = dict(
            row=row, task=task, scenes=len(err_a), pull=pull,
            success_a=int(np.sum(~fail_a)), success_anchored=int(np.sum(err_n < TOLERANCE)),
            success_b=int(np.sum(err_b < TOLERANCE)), b_lower=int(np.sum(j_b < j_a)),
            a_failures=int(np.sum(fail_a)),
            b_lower_among_a_failures=int(np.sum((j_b < j_a) & fail_a)),
            b_right_and_lower_among_a_failures=int(np.sum((j_b < j_a) & fail_a
                                                          & (err_b < TOLERANCE))),
            # where the objective prefers A although A fails and B succeeds: which term is lower
            # for A (A cheaper in registration / bending / variance)
            wrong_preferred=int(np.sum((j_a <= j_b) & fail_a & (err_b < TOLERANCE))),
            wrong_cheaper_in=dict(
                registration=int(np.sum((j_a <= j_b) & fail_a & (err_b < TOLERANCE)
                                        & (reg_a < reg_b))),
                bending=int(np.sum((j_a <= j_b) & fail_a & (err_b < TOLERANCE)
                                   & (bend_a < bend_b))),
                variance=int(np.sum((j_a <= j_b) & fail_a & (err_b < TOLERANCE)
                                    & (var_a < var_b)))),
            reported_equals_recomputed=float(np.max(np.abs(j_reported - j_a) / j_a)),
            terms_a=dict(registration=reg_a.tolist(), bending=bend_a.tolist(),
                         variance=var_a.tolist()),
            terms_b=dict(registration=reg_b.tolist(), bending=bend_b.tolist(),
                         variance=var_b.tolist()),
            errors_a=err_a.tolist(), errors_b=err_b.tolist(), errors_anchored=err_n.tolist(),
            seconds=time.perf_counter() - t0)
        _log(f"diagnose3 {row} {task}: A {row_out['success_a']}/{len(err_a)}, B "
             f"{row_out['success_b']}, J_B < J_A in {row_out['b_lower']} "
             f"({row_out['b_lower_among_a_failures']} of A's {row_out['a_failures']} failures)")
        _write(_part_path(out_dir, "diagnosis3", row, task),
               json.dumps(dict(machine=machine(), seeds=list(seeds), tests_per_set=n_tests,
                               config=config, rows=[row_out]), indent=1))
    return merge_diagnosis3(out_dir) if merge else None


def merge_diagnosis3(out_dir):
    """Combines the part files of :func:`diagnose3` into ``diagnosis.{json,md}``."""
    parts = []
    for row, task in _pairs():
        path = _part_path(out_dir, "diagnosis3", row, task)
        if os.path.exists(path):
            with open(path) as fh:
                parts.append(json.load(fh))
    if not parts:
        raise FileNotFoundError(f"no diagnosis3 part files under {out_dir}/parts")
    result = dict(parts[0])
    result["rows"] = [r for p in parts for r in p["rows"]]
    _write(os.path.join(out_dir, "diagnosis.json"), json.dumps(result, indent=1))
    lines = ["| row | task | scenes | solver (A) within 2 cm | anchored within 2 cm | released (B) "
             "within 2 cm | J(B) < J(A) | of A's failures: J(B) < J(A) | of A's failures: B "
             "right, J(A) <= J(B) | ... A cheaper in registration / bending / variance |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        c = r["wrong_cheaper_in"]
        lines.append(f"| {r['row']} | {r['task']} | {r['scenes']} | {r['success_a']} | "
                     f"{r['success_anchored']} | {r['success_b']} | {r['b_lower']} | "
                     f"{r['b_lower_among_a_failures']} of {r['a_failures']} | "
                     f"{r['wrong_preferred']} | {c['registration']} / {c['bending']} / "
                     f"{c['variance']} |")
    _write(os.path.join(out_dir, "diagnosis.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def _run_parallel(args, stages, option, var_coef):
    """Runs every (stage, row, task[, held-out method]) of ``stages`` as its own process,
    ``args.jobs`` at a time (each compiles its own functions, side by side on the machine's
    cores), logs under ``<out>/logs``, then merges the parts."""
    import subprocess
    import sys

    os.makedirs(os.path.join(args.out, "logs"), exist_ok=True)
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # several processes on one GPU
    env["PYTHONUNBUFFERED"] = "1"
    todo = []
    n_methods = len(heldout_methods(option, var_coef))
    indices = range(n_methods) if args.method_index is None else args.method_index
    for row, task in _pairs(args.only):  # (the varied box, the slowest, first)
        for stage in stages:
            for i in indices if stage == "heldout" else [None]:
                cmd = [sys.executable, os.path.abspath(__file__), "--stage", stage,
                       "--out", args.out, "--only", f"{row}:{task}", "--no-merge",
                       "--option", option, "--var-coef", repr(var_coef), "--jobs", "1"]
                if i is not None:
                    cmd += ["--method-index", str(i)]
                if args.sets is not None:
                    cmd += ["--sets", str(args.sets)]
                if args.tests is not None:
                    cmd += ["--tests", str(args.tests)]
                todo.append((f"{stage}_{row}_{task}" + ("" if i is None else f"_{i}"), cmd))
    # the three methods of the issue first, then the diagnosis, then the earlier solver's rows
    todo.sort(key=lambda item: 1 if "--method-index" not in item[1] else
              0 if int(item[1][item[1].index("--method-index") + 1]) < 3 else 2)
    running, failed = [], []
    while todo or running:
        while todo and len(running) < args.jobs:
            name, cmd = todo.pop(0)
            log = open(os.path.join(args.out, "logs", f"{name}.log"), "w")
            running.append((name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                   env=env), log))
            _log(f"started {name}")
        time.sleep(2.0)
        for item in list(running):
            name, proc, log = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                _log(f"finished {name}: rc {proc.returncode}")
                if proc.returncode:
                    failed.append(name)
    if "heldout" in stages:
        merge_heldout(args.out, jobs=args.jobs)
    if "diagnose" in stages:
        merge_diagnosis(args.out)
    if failed:
        raise SystemExit(f"failed: {failed} (logs under {args.out}/logs)")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--stage", choices=("tune", "tune3", "heldout3", "diagnose3", "heldout",
                                            "diagnose", "final", "all"),
                        default="all", help="final: heldout and diagnose")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "multidemo2"))
    parser.add_argument("--sets", type=int, default=None, help="demo sets per stage (smoke runs)")
    parser.add_argument("--tests", type=int, default=None, help="tests per demo set (smoke runs)")
    parser.add_argument("--option", default=None, help="held-out solver option (default: tuning's)")
    parser.add_argument("--var-coef", type=float, default=None)
    parser.add_argument("--only", action="append", default=None, metavar="ROW:TASK",
                        help="restrict heldout/diagnose to these (row, task) pairs")
    parser.add_argument("--jobs", type=int, default=1,
                        help="heldout/diagnose: run each (stage, row, task) as a process, this "
                             "many at a time, then merge")
    parser.add_argument("--no-merge", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--options", default="multistart",
                        help="tune3: comma-separated solver options")
    parser.add_argument("--method-index", type=int, action="append", default=None,
                        help="heldout: only these methods (indices into heldout_methods)")
    args = parser.parse_args()
    if args.jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {args.jobs}")
    if args.only is not None:
        args.only = [tuple(p.split(":")) for p in args.only]
    os.makedirs(args.out, exist_ok=True)
    _log(f"machine: {machine()}")
    cut = lambda seeds: seeds if args.sets is None else seeds[:args.sets]
    if args.stage in ("heldout3", "diagnose3"):
        with open(os.path.join(args.out, "tuning3.json")) as fh:
            config = json.load(fh)["choice"]["config"]
        if args.stage == "heldout3":
            heldout3(args.out, cut(HELDOUT_SEEDS), args.tests or HELDOUT_TESTS, config,
                     pairs=_pairs(args.only), method_indices=args.method_index,
                     merge=not args.no_merge)
        else:
            diagnose3(args.out, cut(TUNE_SEEDS), args.tests or TUNE_TESTS, config,
                      pairs=_pairs(args.only), merge=not args.no_merge)
        return
    if args.stage == "tune3":
        tune_options(args.out, TUNE_SEEDS[:args.sets or TUNE3_SETS], args.tests or TUNE_TESTS,
                     args.options.split(","), TUNE3_GRID, pairs=_pairs(args.only))
        return
    if args.stage in ("tune", "all"):
        tuned = tune(args.out, cut(TUNE_SEEDS), args.tests or TUNE_TESTS)["choice"]
    elif args.option is None or args.var_coef is None:
        path = os.path.join(args.out, "tuning.json")
        if not os.path.exists(path):  # the committed choice
            path = os.path.join(HERE, "results", "multidemo2", "tuning.json")
        with open(path) as fh:
            tuned = json.load(fh)["choice"]
    else:
        tuned = None
    option = args.option if args.option is not None else tuned["option"]
    var_coef = args.var_coef if args.var_coef is not None else tuned["var_coef"]
    stages = dict(heldout=["heldout"], all=["heldout"], diagnose=["diagnose"],
                  final=["heldout", "diagnose"]).get(args.stage, [])
    if stages and args.jobs > 1:
        _run_parallel(args, stages, option, var_coef)
        return
    pairs = _pairs(args.only)
    if "heldout" in stages:
        heldout(args.out, cut(HELDOUT_SEEDS), args.tests or HELDOUT_TESTS, option, var_coef,
                pairs=pairs, method_indices=args.method_index, merge=not args.no_merge)
    if "diagnose" in stages:
        # an analysis, not a score: on the 16 tuning scenes per task and row (a third of the time)
        diagnose(args.out, cut(TUNE_SEEDS), args.tests or TUNE_TESTS, option, var_coef,
                 pairs=pairs, merge=not args.no_merge)


if __name__ == "__main__":
    main()
