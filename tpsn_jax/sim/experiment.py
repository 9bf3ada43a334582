"""Table I / Fig. 5 of the TPSN paper: a batched hyper-parameter grid search on the insertion task.

Every (method, hyper-parameter setting, offset, perturbation seed) is one
simulated episode; all episodes of a method run as one batch (two compiled
programs, see :mod:`tpsn_jax.sim.episodes`).  A perturbation seed moves the
right pad by a small random (dx, dy) on top of the offset, so every offset has
several distinct episodes.

Two protocols are reported from the same episodes:

* ``per-offset`` (the paper's): for each method and offset, the setting with
  the highest success over that offset's episodes (ties: the first in grid
  order); optimistic by construction, since it is chosen on the episodes it
  is scored on.
* ``held-out``: one setting per method, the best mean success over the
  *tuning* seeds at all offsets, scored on the *held-out* seeds only.

Registration time: one (un-batched, compiled) registration of an offset-10 cm
scene with the method's held-out setting, mean and std of 10 runs on this
machine (the same number is shown under both protocols).
"""

from __future__ import annotations

import itertools
import json
import os
import platform
import time
from typing import Optional

import jax
import numpy as np

from tpsn_jax.sim import episodes, insertion

PAPER = {"tps-rpm": (0.508, 0.040), "tps-rpm-then-tpsn": (0.658, 0.046),
         "tps-rpma": (0.60, 0.522), "tpsn-rpm": (1.00, 0.743)}
NAMES = {"tps_rpm": "tps-rpm", "tps_rpm_then_tpsn": "tps-rpm-then-tpsn", "tps_rpma": "tps-rpma",
         "tpsn_rpm": "tpsn-rpm"}


def grids(mode: str) -> dict:
    """Hyper-parameter grids per method: ``"full"``, ``"quick"`` or ``"toy"``."""
    if mode == "toy":
        base = [dict(bend_final=1e-4), dict(bend_final=1e-3)]
        return {"tps_rpm": base, "tpsn_rpm": base}
    if mode == "quick":
        temps, bend_i, bend_f, priors = (1e-2,), (0.1,), (1e-4, 1e-2), (0.1,)
        betas, ntemps, epss = (1e-2, 1e-1), (0.5,), (0.005, 0.02)
    else:
        temps, bend_i, bend_f, priors = (3e-3, 1e-2, 3e-2), (0.1, 1.0), (1e-4, 1e-3, 1e-2), (0.1, 0.01)
        betas, ntemps, epss = (1e-3, 1e-2, 1e-1), (0.5, 2.0), (0.005, 0.01, 0.02)
    point = [dict(temp_init=t, bend_init=bi, bend_final=bf, outlier_prior=p)
             for t, bi, bf, p in itertools.product(temps, bend_i, bend_f, priors)]
    if mode == "full":  # keep the normal methods' grids a few dozen settings each
        point_small = [g for g in point if g["outlier_prior"] == 0.1 and g["temp_init"] != 3e-3]
    else:
        point_small = point
    return {
        "tps_rpm": point,
        "tps_rpm_then_tpsn": [dict(g, beta=b) for g in point_small for b in betas],
        "tps_rpma": [dict(g, eps=e) for g in point_small for e in epss],
        "tpsn_rpm": [dict(g, beta_final=b, beta_init=b / 100, normal_temp_init=nt)
                     for g in point_small for b in betas for nt in ntemps],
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


def _time_registration(method, hp, repeat=10):
    demo = insertion.demonstration()
    (ys, ss, vs), _ = episodes.test_observations([0.1])
    obs = tuple(np.asarray(a, np.float32) for a in (demo.points, demo.sites, demo.normals))
    fn = jax.jit(lambda y, s, v: episodes.register(method, obs, (y, s, v), **hp).w_nd)
    jax.block_until_ready(fn(ys[0], ss[0], vs[0]))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(ys[0], ss[0], vs[0]))
        times.append(time.perf_counter() - t0)
    return float(np.mean(times)), float(np.std(times))


def machine_name() -> str:
    dev = jax.devices()[0]
    kind = dev.device_kind if dev.platform != "cpu" else (platform.processor() or platform.machine())
    return f"{dev.platform}: {kind}, {os.cpu_count()} CPU cores, jax {jax.__version__}"


def run(mode: str = "quick", out_dir: str = "insertion_results", progress=None,
        methods: Optional[list] = None, mesh=None) -> dict:
    """Runs the grid, writes every output to ``out_dir`` and returns the two tables.

    ``mesh`` (:func:`tpsn_jax.batch_mesh`) splits every batch of episodes
    across its devices; the results equal the single-device run.
    """
    grid = grids(mode)
    methods = list(grid) if methods is None else methods
    offsets, seeds, tune_seeds = settings(mode)
    os.makedirs(out_dir, exist_ok=True)
    records = []
    iterator = progress(methods, desc="methods") if progress else methods
    for method in iterator:
        combos = grid[method]
        rows = [(c, o, s) for c in range(len(combos)) for o in range(len(offsets)) for s in seeds]
        hyper = {k: np.asarray([combos[c][k] for c, _, _ in rows], np.float32) for k in combos[0]}
        batch = episodes.run_episodes(method, [offsets[o] for _, o, _ in rows], hyper,
                                      pad_shifts=np.stack([pad_shift(s, o) for _, o, s in rows]),
                                      mesh=mesh)
        out = batch.outcome
        for i, (c, o, s) in enumerate(rows):
            records.append(dict(method=method, setting=c, offset=float(offsets[o]), seed=int(s),
                                success=bool(out.success[i]), depth=float(out.depth[i]),
                                lateral=float(out.lateral[i]), angle_deg=float(np.degrees(out.angle[i])),
                                grasped=bool(out.grasped[i]), finite=bool(out.finite[i]),
                                reason=insertion.REASONS[int(out.reason[i])],
                                ik_error=float(batch.ik_error[i])))
        records.append(dict(method=method, timings=batch.timings, episodes=len(rows),
                            physics_steps=batch.physics_steps))
    with open(os.path.join(out_dir, "episodes.json"), "w") as fh:
        json.dump(dict(mode=mode, offsets=offsets.tolist(), seeds=seeds, tune_seeds=tune_seeds,
                       grids={m: grid[m] for m in methods}, records=records), fh, indent=1)
    tables = tables_from_records(os.path.join(out_dir, "episodes.json"))
    by_name = {NAMES[m]: m for m in methods}
    held_out = {name: grid[by_name[name]][e["chosen_settings"][0]]
                for name, e in tables["held-out"]["methods"].items()}
    # one registration time per method, with its held-out setting, used in both tables
    reg_time = {name: _time_registration(by_name[name], hp) for name, hp in held_out.items()}
    for protocol, table in tables.items():
        table["machine"] = machine_name()
        for name, entry in table["methods"].items():
            mean, std = reg_time[name]
            entry["registration_time_s"] = {"mean": mean, "std": std}
        with open(os.path.join(out_dir, f"table1_{protocol}.json"), "w") as fh:
            json.dump(table, fh, indent=2)
        with open(os.path.join(out_dir, f"table1_{protocol}.md"), "w") as fh:
            fh.write(table_markdown(table) + "\n")
    per_offset = {name: [grid[by_name[name]][c] for c in e["chosen_settings"]]
                  for name, e in tables["per-offset"]["methods"].items()}
    with open(os.path.join(out_dir, "chosen_hyperparameters.json"), "w") as fh:
        json.dump(dict(held_out=held_out, per_offset=per_offset), fh, indent=2)
    figure(tables, os.path.join(out_dir, "fig5.png"))
    return tables


def tables_from_records(path: str) -> dict:
    """Both protocols' tables recomputed from the per-episode records of ``episodes.json``."""
    with open(path) as fh:
        data = json.load(fh)
    offsets = np.asarray(data["offsets"])
    tune = set(data["tune_seeds"])
    eps = [r for r in data["records"] if "success" in r]
    out = {}
    for protocol in ("per-offset", "held-out"):
        table = {"protocol": protocol, "offsets_cm": (offsets * 100).round(2).tolist(), "methods": {}}
        for method in dict.fromkeys(r["method"] for r in eps):
            mine = [r for r in eps if r["method"] == method]
            n_set = 1 + max(r["setting"] for r in mine)
            succ = np.zeros((n_set, len(offsets), len(data["seeds"])))
            for r in mine:
                o = int(np.argmin(np.abs(offsets - r["offset"])))
                succ[r["setting"], o, data["seeds"].index(r["seed"])] = r["success"]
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
            table["methods"][NAMES[method]] = {
                "success_rate": float(np.mean(by_offset)),
                "success_by_offset": by_offset.tolist(), "episodes": int(n_eps),
                "grid_episodes": int(succ.size), "chosen_settings": chosen}
        out[protocol] = table
    return out


def table_markdown(table: dict) -> str:
    lines = [f"Protocol: {table['protocol']}; machine: {table.get('machine', '?')}", "",
             "| method | success rate | success by offset (" + ", ".join(
                 f"{o:g}" for o in table["offsets_cm"]) + " cm) | registration time (s) | "
             "paper success | paper time (s, 2015 CPU) |", "|---|---|---|---|---|---|"]
    for name, e in table["methods"].items():
        rt = e.get("registration_time_s")
        rt_s = f"{rt['mean']:.4f} ± {rt['std']:.4f}" if rt else "-"
        paper = PAPER.get(name, (None, None))
        lines.append(f"| {name} | {e['success_rate'] * 100:.1f} % | "
                     + " / ".join(f"{v * 100:.0f}" for v in e["success_by_offset"])
                     + f" | {rt_s} | {paper[0] * 100:.1f} % | {paper[1]:.3f} |")
    return "\n".join(lines)


def figure(tables: dict, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = dict(zip(NAMES.values(), ("tab:blue", "tab:orange", "tab:green", "tab:red")))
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
