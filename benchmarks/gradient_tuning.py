"""Gradient tuning vs grid search on the insertion task (held-out protocol).

For each method, tune its continuous hyper-parameters with optax on the
differentiable surrogate (no physics) over the tuning episodes (every offset,
perturbation seeds 0-1), then score the tuned setting with simulated rollouts
on the held-out episodes (seeds 2-3), exactly the episodes of the grid search's
held-out protocol (``benchmarks/results/insertion``).  The settings the grid
holds fixed are fixed here too: the rotation prior (none) and the final
temperature (1e-5 m^2, the grid's resolving value).  TPSN-RPM is also tuned
with learned normal weights.  The grid's chosen settings are re-scored in the
same run, through the same evaluation code, as a check.

    python benchmarks/gradient_tuning.py --out benchmarks/results/tuning
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from tpsn_jax.sim import experiment, tuning  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
GRID_DIR = os.path.join(HERE, "results", "insertion")


def episodes_of(offsets, seeds):
    rows = [(o, s) for o in range(len(offsets)) for s in seeds]
    offs = np.asarray([offsets[o] for o, _ in rows])
    shifts = np.stack([experiment.pad_shift(s, o) for o, s in rows])
    return rows, offs, shifts


def by_offset(success, rows, n_offsets):
    out = np.zeros(n_offsets)
    cnt = np.zeros(n_offsets)
    for (o, _), s in zip(rows, success):
        out[o] += float(s)
        cnt[o] += 1
    return (out / np.maximum(cnt, 1)).tolist()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "results", "tuning"))
    ap.add_argument("--steps", type=int, default=30, help="optax steps per method")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam step (log units)")
    ap.add_argument("--methods", nargs="*", default=list(tuning.BOUNDS))
    ap.add_argument("--rot-prior", default="none", choices=sorted(experiment.ROT_PRIORS))
    ap.add_argument("--markdown-only", action="store_true",
                    help="rewrite tuning.md from an existing tuning.json")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if args.markdown_only:
        with open(os.path.join(args.out, "tuning.json")) as fh:
            md = markdown(json.load(fh))
        with open(os.path.join(args.out, "tuning.md"), "w") as fh:
            fh.write(md + "\n")
        print(md)
        return
    t_start = time.perf_counter()

    offsets, seeds, tune_seeds = experiment.settings("full")
    held_seeds = [s for s in seeds if s not in tune_seeds]
    t_rows, t_offs, t_shifts = episodes_of(offsets, tune_seeds)
    h_rows, h_offs, h_shifts = episodes_of(offsets, held_seeds)
    problem = tuning.tuning_problem(t_offs, t_shifts)
    fixed = dict(rot_coef=experiment.ROT_PRIORS[args.rot_prior], temp_final=1e-5)

    with open(os.path.join(GRID_DIR, "table1_held-out.json")) as fh:
        grid_table = json.load(fh)
    with open(os.path.join(GRID_DIR, "chosen_hyperparameters.json")) as fh:
        grid_chosen = json.load(fh)["held_out"]
    path = os.path.join(GRID_DIR, "episodes.json")
    if not os.path.exists(path):
        path += ".gz"  # the committed grid is stored compressed
    grid_records = [r for r in experiment.load_records(path)["records"] if "timings" in r]
    grid_time = {r["method"]: sum(r["timings"].values()) for r in grid_records}

    variants = [(m, False) for m in args.methods]
    if "tpsn-rpm" in args.methods:
        variants.append(("tpsn-rpm", True))
    rows = []
    for method, learn in variants:
        name = method + (" + learned normal weights" if learn else "")
        res = tuning.tune(method, problem, n_steps=args.steps, learning_rate=args.lr,
                          learn_normal_weights=learn, fixed=fixed)
        t_pred = tuning.surrogate_terms(method, {k: np.log(np.float32(res.hyper[k]))
                                                 for k in tuning.BOUNDS[method]},
                                        tuning.tuning_problem(h_offs, h_shifts),
                                        None if res.theta is None else res.theta, fixed)
        succ, outcome, timings = tuning.evaluate(method, res.hyper, h_offs, h_shifts,
                                                 theta=res.theta)
        row = dict(method=name, tuning="gradient (surrogate)",
                   success_rate=float(np.mean(succ)),
                   success_by_offset=by_offset(succ, h_rows, len(offsets)),
                   held_out_episodes=len(h_rows), tuning_wall_time_s=res.wall_time_s,
                   tuning_compile_time_s=res.compile_time_s, tuning_sim_episodes=0,
                   tuning_registrations=res.registrations, optax_steps=args.steps,
                   surrogate_history=res.history.tolist(), best_step=res.best_step,
                   hyper=res.hyper, theta=None if res.theta is None else res.theta.tolist(),
                   predicted_success_held_out=float(np.mean(np.asarray(t_pred.success))),
                   predicted_vs_sim_agreement=float(np.mean(np.asarray(t_pred.success) == succ)),
                   eval_timings=timings)
        rows.append(row)
        print(f"{name}: success {row['success_rate']:.3f}, tuning {res.wall_time_s:.1f} s, "
              f"surrogate {res.history[0]:.3f} -> {res.history[res.best_step]:.3f}", flush=True)
        if learn:
            continue
        gname = method
        hp = dict(grid_chosen[gname], rot_coef=fixed["rot_coef"])
        gsucc, _, _ = tuning.evaluate(method, hp, h_offs, h_shifts)
        g = grid_table["methods"][gname]
        rows.append(dict(method=gname, tuning="grid search",
                         success_rate=g["success_rate"], success_by_offset=g["success_by_offset"],
                         held_out_episodes=g["episodes"], tuning_wall_time_s=grid_time[method],
                         tuning_sim_episodes=g["grid_episodes"],
                         tuning_registrations=g["grid_episodes"],
                         grid_settings=g["grid_episodes"] // (len(offsets) * len(seeds)),
                         hyper=hp, rescored_success_rate=float(np.mean(gsucc))))
    machine = experiment.machine_name()
    out = dict(machine=machine, offsets_cm=(np.asarray(offsets) * 100).round(2).tolist(),
               tune_seeds=tune_seeds, held_out_seeds=held_seeds, steps=args.steps, lr=args.lr,
               rows=rows, total_wall_time_s=time.perf_counter() - t_start,
               grid_machine=grid_table.get("machine"))
    with open(os.path.join(args.out, "tuning.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    md = markdown(out)
    with open(os.path.join(args.out, "tuning.md"), "w") as fh:
        fh.write(md + "\n")
    with open(os.path.join(args.out, "COMMAND.md"), "w") as fh:
        fh.write(f"Produced on {machine} with\n\n    python benchmarks/gradient_tuning.py "
                 f"--out benchmarks/results/tuning --steps {args.steps} --lr {args.lr}\n\n"
                 f"({out['total_wall_time_s']:.0f} s wall time in all, simulated evaluation "
                 "included). "
                 "Grid-search rows are read from `../insertion/` (the `tpsn-jax insertion` full "
                 f"grid, {grid_table.get('machine')}); their chosen settings were re-scored in "
                 "this run through the same evaluation code (`rescored_success_rate` in "
                 "`tuning.json`).\n")
    print(md)


def markdown(out):
    lines = [f"Held-out protocol (offsets {', '.join(f'{o:g}' for o in out['offsets_cm'])} cm; "
             f"tuning seeds {out['tune_seeds']}, held-out seeds {out['held_out_seeds']}); "
             f"machine: {out['machine']}", "",
             "| method | tuning | held-out success | success by offset (%) | tuning wall time (s) "
             "| simulated episodes to tune | registrations to tune |",
             "|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        extra = ""
        if "rescored_success_rate" in r:
            extra = f" (re-scored: {r['rescored_success_rate'] * 100:.1f} %)"
        reg = r["tuning_registrations"]
        reg_s = (f"{reg} (fwd+bwd, {r['optax_steps']} steps)" if r["tuning"].startswith("grad")
                 else f"{reg} (fwd)")
        lines.append(f"| {r['method']} | {r['tuning']} | {r['success_rate'] * 100:.1f} %{extra} | "
                     + " / ".join(f"{v * 100:.0f}" for v in r["success_by_offset"])
                     + f" | {r['tuning_wall_time_s']:.1f} | {r['tuning_sim_episodes']} | {reg_s} |")
    lines += ["", "Held-out success: simulated rollouts of the chosen setting on the held-out "
              "episodes (the same episodes for both tunings). Tuning wall time: gradient rows, the "
              "optax loop on the surrogate, compilation included, no physics; grid rows, the "
              "grid's recorded register + execute time for the method (compilation included; it "
              "simulates every seed, the held-out ones too, so its held-out scoring comes free). "
              "Registrations to tune: gradient rows, iterates x tuning episodes, each a forward "
              "and reverse pass through the anneal; grid rows, one forward registration per "
              "simulated episode. Learned normal weights: 2 sigmoid(theta . phi_k) over site "
              "features (see tpsn_jax.sim.tuning)."]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
