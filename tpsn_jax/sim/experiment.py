"""Table I / Fig. 5 of the TPSN paper: a batched hyper-parameter grid search on the insertion task.

Every (method, hyper-parameter setting, offset, perturbation seed) is one
simulated episode; all episodes of a method run as one batch (two compiled
programs, see :mod:`tpsn_jax.sim.episodes`).  A perturbation seed moves the
right pad by a small random (dx, dy) on top of the offset, so every offset has
several distinct episodes.

**Grids** (fixed before the runs; the same rules for every method).  Every
method searches the same point grid ``P``: initial temperature
``{3e-3, 1e-2, 3e-2}`` m^2 (a tenth of the largest squared distance is the
reference's advice: ~1e-2 here), final temperature ``{1e-4, 1e-5}`` m^2 (the
lfd default, and sqrt(T) = 3 mm, a quarter of the closest corners' 2 cm
spacing, which the lfd default does not resolve), initial bend ``{0.1, 1}``
and final bend ``{1e-4, 1e-3, 1e-2}`` (TPS units for both kernels: from
interpolating to ~2 mm of residual at a 20 cm offset, see RESULTS.md), outlier
prior 0.1.  The normal methods add their own parameters to ``P``: TPS-RPM
then TPSN the final-fit normal weight ``beta in {1e-3, 1e-2, 1e-1}`` m^2;
TPS-RPMA the artificial-point distance ``eps in {0.5, 1, 2}`` cm; TPSN-RPM
``beta_final in {1e-3, 1e-2, 1e-1}`` (``beta_init = beta_final / 100``) and
initial normal temperature ``{0.5, 2}`` (final 0.05).  **Rotation prior**: the
paper's objective has none, so no method gets one (``rot_prior="none"``);
lfd's z-stiff prior ``(1e-4, 1e-4, 1e-1)`` for all four methods is the
labelled sensitivity variant ``rot_prior="lfd"``.

Reported from the same episodes:

* ``per-offset`` (the paper's "grid search for each offset and algorithm"):
  for each method and offset, the setting with the highest success over that
  offset's episodes (ties: the first in grid order); optimistic by
  construction, since it is chosen on the episodes it is scored on.
* ``held-out``: one setting per method, the best mean success over the
  *tuning* seeds at all offsets, scored on the *held-out* seeds only.
* per offset, how many grid settings succeed in every episode there, and
  the failure reasons over the whole grid.

Registration time: one (un-batched, compiled) registration of an offset-10 cm
scene with the method's held-out setting, mean and std of 10 runs on this
machine (the same number is shown under both protocols).
"""

from __future__ import annotations

import collections
import concurrent.futures
import gzip
import itertools
import json
import os
import platform
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from tpsn_jax._src import validate
from tpsn_jax.sim import episodes, insertion, mujoco_physics
from tpsn_jax.sim import methods as method_table

PAPER = {"tps-rpm": (0.508, 0.040), "tps-rpm-then-tpsn": (0.658, 0.046),
         "tps-rpma": (0.60, 0.522), "tpsn-rpm": (1.00, 0.743)}
ROT_PRIORS = {"none": 0.0, "lfd": (1e-4, 1e-4, 1e-1)}


def grids(mode: str) -> dict:
    """Hyper-parameter grids per method: ``"full"``, ``"quick"`` or ``"toy"``."""
    if mode == "toy":
        base = [dict(bend_final=1e-4, temp_final=1e-5), dict(bend_final=1e-2, temp_final=1e-5)]
        return {"tps-rpm": base, "tpsn-rpm": [dict(g, beta_final=1e-2, beta_init=1e-4)
                                             for g in base]}
    if mode == "quick":
        temps, temps_f, bend_i, bend_f = (1e-2,), (1e-5,), (0.1,), (1e-4, 1e-2)
        betas, ntemps, epss = (1e-2, 1e-1), (0.5,), (0.005, 0.02)
    else:
        temps, temps_f, bend_i, bend_f = (3e-3, 1e-2, 3e-2), (1e-4, 1e-5), (0.1, 1.0), (1e-4, 1e-3,
                                                                                        1e-2)
        betas, ntemps, epss = (1e-3, 1e-2, 1e-1), (0.5, 2.0), (0.005, 0.01, 0.02)
    point = [dict(temp_init=t, temp_final=tf, bend_init=bi, bend_final=bf, outlier_prior=0.1)
             for t, tf, bi, bf in itertools.product(temps, temps_f, bend_i, bend_f)]
    return {
        "tps-rpm": point,
        "tps-rpm-then-tpsn": [dict(g, beta=b) for g in point for b in betas],
        "tps-rpma": [dict(g, eps=e) for g in point for e in epss],
        "tpsn-rpm": [dict(g, beta_final=b, beta_init=b / 100, normal_temp_init=nt)
                     for g in point for b in betas for nt in ntemps],
    }


def settings(mode: str):
    """Offsets (m), perturbation seeds, and which seeds tune the held-out protocol."""
    if mode == "toy":
        return np.array([0.0, 0.1]), [0], [0]
    if mode == "quick":
        return np.array([0.0, 0.05, 0.10, 0.15, 0.20]), [0, 1], [0]
    return np.arange(0.0, 0.2001, 0.025), [0, 1, 2, 3], [0, 1]


def pad_shift(seed: int, offset_index: int) -> np.ndarray:
    """The (dx, dy) pad perturbation of a seed (seed 0: none), metres."""
    if seed == 0:
        return np.zeros(2)
    rng = np.random.default_rng(1000 * seed + offset_index)
    return rng.uniform(-0.01, 0.01, size=2)


def _single_registration(method, hyper_keys, task, fixed):
    """One compiled single-scene registration (hyper-parameters as arguments)."""
    demo = insertion.demonstration(task)
    (ys, ss, vs), _ = episodes.test_observations([0.1], task=task)
    obs = tuple(np.asarray(a, np.float32) for a in (demo.points, demo.sites, demo.normals))
    x, xs, xu = obs
    fn = jax.jit(lambda y, s, v, hp: method_table.register(
        method, x, y, xs, xu, s, v, **dict(method_table.DEFAULTS[method], **fixed, **hp)).w_nd)
    hp = {k: jax.ShapeDtypeStruct((), jnp.float32) for k in hyper_keys}
    return fn.lower(ys[0], ss[0], vs[0], hp).compile(), (ys[0], ss[0], vs[0])


def _time_registration(compiled, hp, repeat=10):
    fn, scene = compiled
    hp = {k: np.float32(v) for k, v in hp.items()}
    jax.block_until_ready(fn(*scene, hp))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*scene, hp))
        times.append(time.perf_counter() - t0)
    return float(np.mean(times)), float(np.std(times))


def machine_name() -> str:
    dev = jax.devices()[0]
    kind = dev.device_kind if dev.platform != "cpu" else (platform.processor() or platform.machine())
    return f"{dev.platform}: {kind}, {mujoco_physics.cpu_cores()} CPU cores, jax {jax.__version__}"


def _write_atomic(path: str, text: str):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def run_grid(mode: str = "quick", *, task: insertion.Task = insertion.DEFAULT_TASK,
             rot_prior: str = "none", methods: Optional[list] = None, offsets=None, seeds=None,
             tune_seeds=None, progress=None, mesh=None, backend: str = "auto",
             model: Optional[insertion.SceneModel] = None,
             chunk: Optional[int] = None) -> dict:
    """Runs every episode of a grid and returns the records (nothing is written).

    Args:
      mode: grid size, see :func:`grids` and :func:`settings`.
      task: the scene variant (:class:`~tpsn_jax.sim.insertion.Task`).
      rot_prior: ``"none"`` (the paper's objective) or ``"lfd"`` (z-stiff),
        the same for every method.
      methods: subset of the grid's methods.
      offsets, seeds, tune_seeds: override :func:`settings` (m; ints).
      mesh: optional device mesh, see :func:`run`.
      backend: physics backend (:func:`tpsn_jax.sim.episodes.resolve_backend`);
        every method's episodes run in chunks of one shape, so IK and physics
        compile once per grid.
      model: the scene's :class:`~tpsn_jax.sim.insertion.SceneModel` for
        ``task`` (default: ``insertion.build_model(task)``).
      chunk: episodes per compiled IK / physics call (default: 256 on C
        MuJoCo, 512 on MJX on CPU, 2048 on MJX on an accelerator, where
        larger batches run more episodes a second but compile longer).

    Returns:
      The ``episodes.json`` content: mode, task, offsets, seeds, grids,
      records (one per episode, plus one timing record per method).
    """
    if rot_prior not in ROT_PRIORS:
        raise ValueError(f"rot_prior must be one of {sorted(ROT_PRIORS)}, got {rot_prior!r}")
    if chunk is not None:
        chunk = validate.count(chunk, "chunk")
    grid = grids(mode)
    methods = list(grid) if methods is None else methods
    d_off, d_seeds, d_tune = settings(mode)
    offsets = d_off if offsets is None else np.asarray(offsets, float)
    seeds = d_seeds if seeds is None else list(seeds)
    tune_seeds = d_tune if tune_seeds is None else list(tune_seeds)
    fixed = dict(rot_coef=ROT_PRIORS[rot_prior])
    demo = insertion.demonstration(task)
    model = insertion.build_model(task) if model is None else model
    backend = episodes.resolve_backend(backend, mesh)
    most = max(len(grid[m]) for m in methods) * len(offsets) * len(seeds)
    if chunk is None:
        chunk = 256 if backend == "mujoco" else 512 if jax.default_backend() == "cpu" else 2048
    chunk = min(chunk, most)
    records = []
    rows_of = {m: [(c, o, s) for c in range(len(grid[m])) for o in range(len(offsets))
                   for s in seeds] for m in methods}
    # the methods' registration programs compile in threads while earlier methods run
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=2) if mesh is None else None
    programs = {}
    if pool is not None:
        for m in methods:
            programs[m] = pool.submit(_timed, episodes.registration_program, m, len(rows_of[m]),
                                      tuple(grid[m][0]), demo, fixed)
    iterator = progress(methods, desc="methods") if progress else methods
    for method in iterator:
        combos = grid[method]
        rows = rows_of[method]
        hyper = {k: np.asarray([combos[c][k] for c, _, _ in rows], np.float32) for k in combos[0]}
        program, compile_s = programs[method].result() if method in programs else (None, None)
        batch = episodes.run_episodes(method, [offsets[o] for _, o, _ in rows], hyper,
                                      pad_shifts=np.stack([pad_shift(s, o) for _, o, s in rows]),
                                      demo=demo, mesh=mesh, fixed=fixed, backend=backend,
                                      chunk=chunk, program=program, model=model)
        if compile_s is not None:  # compiled in a thread, concurrently with other work
            batch.timings["register_compile"] = compile_s
        out = batch.outcome
        cmd = batch.commanded
        for i, (c, o, s) in enumerate(rows):
            records.append(dict(method=method, setting=c, offset=float(offsets[o]), seed=int(s),
                                success=bool(out.success[i]), depth=float(out.depth[i]),
                                lateral=float(out.lateral[i]),
                                angle_deg=float(np.degrees(out.angle[i])),
                                yaw_deg=float(np.degrees(out.yaw[i])),
                                grasped=bool(out.grasped[i]), finite=bool(out.finite[i]),
                                reason=insertion.REASONS[int(out.reason[i])],
                                ik_error=float(batch.ik_error[i]),
                                cmd_tilt_deg=float(np.degrees(cmd["tilt"][i])),
                                cmd_yaw_deg=float(np.degrees(cmd["yaw"][i])),
                                cmd_lateral_mm=float(1000 * cmd["lateral"][i]),
                                cmd_entry_mm=float(1000 * cmd["entry"][i]),
                                cmd_grasp_mm=float(1000 * cmd["grasp"][i])))
        records.append(dict(method=method, timings=batch.timings, episodes=len(rows),
                            physics_steps=batch.physics_steps))
    if pool is not None:
        pool.shutdown()
    return dict(mode=mode, backend=backend, task=task.describe(),
                rot_prior=rot_prior, offsets=offsets.tolist(), seeds=seeds,
                tune_seeds=tune_seeds, grids={m: grid[m] for m in methods}, records=records)


def run(mode: str = "quick", out_dir: str = "insertion_results", progress=None,
        methods: Optional[list] = None, mesh=None, task: insertion.Task = insertion.DEFAULT_TASK,
        rot_prior: str = "none", backend: str = "auto", chunk: Optional[int] = None) -> dict:
    """Runs the grid, writes every output to ``out_dir`` and returns the two tables.

    ``mesh`` (:func:`tpsn_jax.batch_mesh`) splits every batch of episodes
    across its devices; the results equal the single-device run.  ``task``,
    ``rot_prior``, ``backend`` and ``chunk`` as in :func:`run_grid`.
    """
    if rot_prior not in ROT_PRIORS:
        raise ValueError(f"rot_prior must be one of {sorted(ROT_PRIORS)}, got {rot_prior!r}")
    fixed = dict(rot_coef=ROT_PRIORS[rot_prior])
    grid_all = grids(mode)
    # the single-registration programs timed below compile in a thread while the grid runs
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        singles = {m: pool.submit(_single_registration, m, tuple(grid_all[m][0]), task, fixed)
                   for m in (list(grid_all) if methods is None else methods)}
        data = run_grid(mode, task=task, rot_prior=rot_prior, methods=methods,
                        progress=progress, mesh=mesh, backend=backend, chunk=chunk)
        singles = {m: f.result() for m, f in singles.items()}
    os.makedirs(out_dir, exist_ok=True)
    _write_atomic(os.path.join(out_dir, "episodes.json"),
                  json.dumps(data, separators=(",", ":")))
    grid = data["grids"]
    tables = tables_from_records(data)
    held_out = {name: grid[name][e["chosen_settings"][0]]
                for name, e in tables["held-out"]["methods"].items()}
    # one registration time per method, with its held-out setting, used in both tables
    reg_time = {name: _time_registration(singles[name], hp) for name, hp in held_out.items()}
    for protocol, table in tables.items():
        table["machine"] = machine_name()
        for name, entry in table["methods"].items():
            mean, std = reg_time[name]
            entry["registration_time_s"] = {"mean": mean, "std": std}
        _write_atomic(os.path.join(out_dir, f"table1_{protocol}.json"), json.dumps(table, indent=2))
        _write_atomic(os.path.join(out_dir, f"table1_{protocol}.md"),
                      table_markdown(table) + "\n")
    per_offset = {name: [grid[name][c] for c in e["chosen_settings"]]
                  for name, e in tables["per-offset"]["methods"].items()}
    _write_atomic(os.path.join(out_dir, "chosen_hyperparameters.json"),
                  json.dumps(dict(held_out=held_out, per_offset=per_offset), indent=2))
    _write_atomic(os.path.join(out_dir, "grid_summary.md"), grid_summary_markdown(data) + "\n")
    figure(tables, os.path.join(out_dir, "fig5.png"))
    return tables


def _success_array(data, method):
    offsets = np.asarray(data["offsets"])
    mine = [r for r in data["records"] if "success" in r and r["method"] == method]
    n_set = 1 + max(r["setting"] for r in mine)
    succ = np.zeros((n_set, len(offsets), len(data["seeds"])))
    for r in mine:
        o = int(np.argmin(np.abs(offsets - r["offset"])))
        succ[r["setting"], o, data["seeds"].index(r["seed"])] = r["success"]
    return succ, mine


def load_records(data) -> dict:
    """The ``episodes.json`` content from a dict or a path (``.json`` or ``.json.gz``).

    Method names are the core's (:data:`tpsn_jax.sim.methods.METHODS`); files
    written with the old underscored names are converted
    (:func:`tpsn_jax.sim.methods.canonical_names`).
    """
    if isinstance(data, (str, os.PathLike)):
        path = os.fspath(data)
        opener = gzip.open if path.endswith(".gz") else open
        with opener(path, "rt") as fh:
            data = json.load(fh)
    return method_table.canonical_names(data)


def tables_from_records(data) -> dict:
    """Both protocols' tables recomputed from the per-episode records.

    ``data`` is the content of ``episodes.json`` (a dict) or its path.
    """
    data = load_records(data)
    offsets = np.asarray(data["offsets"])
    tune = set(data["tune_seeds"])
    methods = list(dict.fromkeys(r["method"] for r in data["records"] if "success" in r))
    out = {}
    for protocol in ("per-offset", "held-out"):
        table = {"protocol": protocol, "offsets_cm": (offsets * 100).round(2).tolist(),
                 "task": data.get("task"), "rot_prior": data.get("rot_prior"),
                 "backend": data.get("backend"), "methods": {}}
        for method in methods:
            succ, _ = _success_array(data, method)
            if protocol == "per-offset":
                by_offset_all = succ.mean(axis=2)  # (setting, offset)
                best = by_offset_all.argmax(axis=0)
                by_offset = by_offset_all[best, np.arange(len(offsets))]
                chosen = best.tolist()
                n_eps = succ.shape[1] * succ.shape[2]
            else:
                t_idx = [i for i, s in enumerate(data["seeds"]) if s in tune]
                h_idx = [i for i, s in enumerate(data["seeds"]) if s not in tune] or t_idx
                best = int(succ[:, :, t_idx].mean(axis=(1, 2)).argmax())
                by_offset = succ[best][:, h_idx].mean(axis=1)
                chosen = [best]
                n_eps = len(offsets) * len(h_idx)
            table["methods"][method] = {
                "success_rate": float(np.mean(by_offset)),
                "success_by_offset": by_offset.tolist(), "episodes": int(n_eps),
                "grid_episodes": int(succ.size), "chosen_settings": chosen,
                "settings": int(succ.shape[0]),
                "settings_succeeding_by_offset": succ.min(axis=2).sum(axis=0).astype(int).tolist(),
                "grid_success_by_offset": succ.mean(axis=(0, 2)).tolist()}
        out[protocol] = table
    return out


def grid_summary(data) -> dict:
    """Per method: failure reasons over the grid and commanded-pose medians by offset.

    ``held_out_setting`` holds the same per offset for the held-out protocol's
    chosen setting alone.
    """
    data = load_records(data)
    held = tables_from_records(data)["held-out"]["methods"]
    offsets = np.asarray(data["offsets"])
    out = {}
    for method in dict.fromkeys(r["method"] for r in data["records"] if "success" in r):
        succ, mine = _success_array(data, method)
        reasons = collections.Counter(r["reason"] for r in mine)
        by_off = []
        for o in offsets:
            rs = [r for r in mine if abs(r["offset"] - o) < 1e-9]
            by_off.append(dict(
                offset_cm=round(float(o) * 100, 2),
                settings_succeeding=int(succ.min(axis=2).sum(axis=0)[
                    int(np.argmin(np.abs(offsets - o)))]),
                grid_success=float(np.mean([r["success"] for r in rs])),
                cmd_tilt_deg_median=float(np.median([r.get("cmd_tilt_deg", np.nan) for r in rs])),
                cmd_yaw_deg_median=float(np.median([r.get("cmd_yaw_deg", np.nan) for r in rs])),
                cmd_lateral_mm_median=float(np.median([r.get("cmd_lateral_mm", np.nan)
                                                       for r in rs])),
                cmd_grasp_mm_median=float(np.median([r.get("cmd_grasp_mm", np.nan)
                                                     for r in rs])),
                cmd_entry_mm_median=float(np.median([r.get("cmd_entry_mm", np.nan)
                                                     for r in rs])),
                reasons=dict(collections.Counter(r["reason"] for r in rs))))
        chosen = held[method]["chosen_settings"][0]
        setting = []
        for o in offsets:
            rs = [r for r in mine if abs(r["offset"] - o) < 1e-9 and r["setting"] == chosen]
            med = lambda key: float(np.median([r.get(key, np.nan) for r in rs]))
            setting.append(dict(offset_cm=round(float(o) * 100, 2),
                                success=float(np.mean([r["success"] for r in rs])),
                                cmd_tilt_deg=med("cmd_tilt_deg"), cmd_yaw_deg=med("cmd_yaw_deg"),
                                cmd_entry_mm=med("cmd_entry_mm"), cmd_grasp_mm=med("cmd_grasp_mm"),
                                angle_deg=med("angle_deg"),
                                reasons=dict(collections.Counter(r["reason"] for r in rs))))
        out[method] = dict(settings=int(succ.shape[0]), episodes=len(mine),
                                  reasons=dict(reasons), by_offset=by_off,
                                  held_out_setting=dict(index=chosen, by_offset=setting))
    return out


def grid_summary_markdown(data) -> str:
    """:func:`grid_summary` as markdown tables."""
    data = load_records(data)
    summ = grid_summary(data)
    clearance = (data.get("task") or {}).get("clearance", insertion.DEFAULT_TASK.clearance)
    offsets_cm = [f"{o * 100:g}" for o in data["offsets"]]
    lines = ["Settings that succeed in every episode at an offset (of the grid's settings):", "",
             "| method | settings | " + " | ".join(f"{o} cm" for o in offsets_cm) + " |",
             "|---|---|" + "---|" * len(offsets_cm)]
    for name, e in summ.items():
        lines.append(f"| {name} | {e['settings']} | "
                     + " | ".join(str(b["settings_succeeding"]) for b in e["by_offset"]) + " |")
    lines += ["", "Median commanded needle errors over the grid: final tilt / yaw (deg), axis "
              "offset at the pad's top face as the leading end enters / in-hand grasp offset "
              f"(mm); the hole's clearance is {1000 * clearance:g} mm:", "",
              "| method | " + " | ".join(f"{o} cm" for o in offsets_cm) + " |",
              "|---|" + "---|" * len(offsets_cm)]
    for name, e in summ.items():
        lines.append(f"| {name} | " + " | ".join(
            f"{b['cmd_tilt_deg_median']:.1f} / {b['cmd_yaw_deg_median']:.1f} / "
            f"{b['cmd_entry_mm_median']:.1f} / {b['cmd_grasp_mm_median']:.1f}"
            for b in e["by_offset"]) + " |")
    lines += ["", "The held-out protocol's chosen setting, all seeds: success / median commanded "
              "tilt (deg) / entry offset (mm) / in-hand offset (mm) / final needle angle (deg):",
              "", "| method | " + " | ".join(f"{o} cm" for o in offsets_cm) + " |",
              "|---|" + "---|" * len(offsets_cm)]
    for name, e in summ.items():
        lines.append(f"| {name} | " + " | ".join(
            f"{b['success'] * 100:.0f} % / {b['cmd_tilt_deg']:.1f} / {b['cmd_entry_mm']:.1f} / "
            f"{b['cmd_grasp_mm']:.1f} / {b['angle_deg']:.0f}"
            for b in e["held_out_setting"]["by_offset"]) + " |")
    reasons = [r for r in insertion.REASONS]
    lines += ["", "Outcomes over the whole grid (episodes):", "",
              "| method | " + " | ".join(reasons) + " |", "|---|" + "---|" * len(reasons)]
    for name, e in summ.items():
        lines.append(f"| {name} | " + " | ".join(str(e["reasons"].get(r, 0)) for r in reasons)
                     + " |")
    return "\n".join(lines)


def table_markdown(table: dict) -> str:
    task = table.get("task") or {}
    lines = [f"Protocol: {table['protocol']}; machine: {table.get('machine', '?')}; "
             f"physics: {table.get('backend', '?')}; task: {task}; "
             f"rotation prior: {table.get('rot_prior')}", "",
             "| method | success rate | success by offset (" + ", ".join(
                 f"{o:g}" for o in table["offsets_cm"]) + " cm) | settings succeeding | "
             "registration time (s) | paper success | paper time (s, 2015 CPU) |",
             "|---|---|---|---|---|---|---|"]
    for name, e in table["methods"].items():
        rt = e.get("registration_time_s")
        rt_s = f"{rt['mean']:.4f} ± {rt['std']:.4f}" if rt else "-"
        paper = PAPER.get(name, (None, None))
        lines.append(f"| {name} | {e['success_rate'] * 100:.1f} % | "
                     + " / ".join(f"{v * 100:.0f}" for v in e["success_by_offset"])
                     + f" | {' / '.join(str(v) for v in e['settings_succeeding_by_offset'])}"
                     f" of {e['settings']} | {rt_s} | {paper[0] * 100:.1f} % | {paper[1]:.3f} |")
    return "\n".join(lines)


def figure(tables: dict, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    colors = dict(zip(method_table.METHODS, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    ax = axes[0]
    for protocol, style in (("per-offset", "-"), ("held-out", "--")):
        t = tables[protocol]
        for name, e in t["methods"].items():
            ax.plot(t["offsets_cm"], np.asarray(e["success_by_offset"]) * 100, style, marker="o",
                    color=colors[name], label=f"{name} ({protocol})")
    ax.set_xlabel("offset (cm)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.set_title("Insertion success vs pad offset (Fig. 5)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[1]
    t = tables["per-offset"]
    for name, e in t["methods"].items():
        ax.plot(t["offsets_cm"], 100 * np.asarray(e["settings_succeeding_by_offset"])
                / e["settings"], marker="o", color=colors[name], label=name)
    ax.set_xlabel("offset (cm)")
    ax.set_ylabel("grid settings succeeding in every episode (%)")
    ax.set_ylim(-5, 105)
    ax.set_title("How much of each grid works")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
