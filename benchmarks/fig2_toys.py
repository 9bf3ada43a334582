"""Reproduction of the paper's Fig. 2: TPS-RPM vs TPSN-RPM on 2-D toy shapes.

Protocol (paper §V-A): both methods share the final temperature and bending
coefficient (``FINAL``: 1e-5 m^2, whose sqrt(T) = 3 mm resolves the 2.5 cm
spacing, and 1e-4 in the TPS kernel's units; no rotation prior, as the
paper's objective); their other hyper-parameters come from a small grid, each
method keeping the setting with the lowest energy of its own objective (the
sum of its final cost terms).  The whole grid of one method runs as one ``vmap``
(one compile).  Metrics:

* corner error: mean distance between warped source corners and the
  corresponding target corners (paper units, 1 unit = 1 cm here);
* normal angle error: mean angle between each warped source normal
  ``J_f(s) u`` and the normal of the target site nearest to ``f(s)``;
* bending energy: ``\\int |D^2 f|_F^2`` over the source's bounding box
  (numerical quadrature of autodiff Hessians; kernel independent, so the
  ``r^2 log r`` and ``r^3`` splines are comparable), plus each method's own
  bending term;
* run time of one registration with the chosen setting (compile apart).

Usage: ``python benchmarks/fig2_toys.py [--quick]``; writes
``benchmarks/results/fig2_toys.{png,json,md}``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import tpsn_jax as tj
from tpsn_jax import datasets as toys

HERE = os.path.dirname(os.path.abspath(__file__))
UNIT = 0.01  # metres per paper unit
# the same rules as the insertion protocol: a final temperature that resolves the 2.5 unit
# spacing (sqrt(T) = 3 mm), bend in the TPS kernel's units for both kernels, no rotation prior
FINAL = dict(temp_final=1e-5, bend_final=1e-4, rot_coef=0.0)


FIXED_BETA = 0.1  # the "normals matter" variant shown beside the protocol's choice
BETA_SWEEP = (1e-4, 1e-3, 1e-2, 1e-1)


def grids(quick):
    temps = (3e-3, 1e-2, 3e-2)
    bends = (1e-2, 1e-1, 1.0)
    betas = (1e-4, 1e-3, 1e-2) if not quick else (1e-3, 1e-2)
    ntemps = (0.5, 2.0) if not quick else (0.5,)
    tps_grid = [dict(temp_init=t, bend_init=b) for t, b in itertools.product(temps, bends)]
    tpsn_grid = [dict(temp_init=t, bend_init=b, beta_final=be, beta_init=be / 100,
                      normal_temp_init=nt)
                 for t, b, be, nt in itertools.product(temps, bends, betas, ntemps)]
    return tps_grid, tpsn_grid


def _stack(grid):
    return {k: jnp.asarray([g[k] for g in grid], jnp.float32) for k in grid[0]}


def fixed_beta_grid(tpsn_grid, beta):
    seen, out = set(), []
    for g in tpsn_grid:
        key = (g["temp_init"], g["bend_init"], g["normal_temp_init"])
        if key not in seen:
            seen.add(key)
            out.append(dict(g, beta_final=beta, beta_init=beta / 100))
    return out


def _clouds(src, tgt):
    """The toy outlines as (source, target) Clouds: points plus normals at their sites."""
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return (tj.Cloud.create(f32(src.points), f32(src.normals), sites=f32(src.sites)),
            tj.Cloud.create(f32(tgt.points), f32(tgt.normals), sites=f32(tgt.sites)))


def _solver(method):
    """``(source, target, hp) -> Registration`` of one method with the shared ``FINAL`` settings."""
    if method == "TPS-RPM":
        return lambda a, b, hp: tj.tps_rpm(a.points, b.points, **FINAL, **hp)
    return lambda a, b, hp: tj.tpsn_rpm(a, b, normal_temp_final=0.05, **FINAL, **hp)


def run_method(method, src, tgt, grid):
    """Runs every grid setting in one vmap; returns (best setting, energies)."""
    source, target = _clouds(src, tgt)
    solve = _solver(method)
    fn = lambda hp: solve(source, target, hp).total_cost  # noqa: E731
    energies = np.asarray(jax.jit(jax.vmap(fn))(_stack(grid)))
    energies = np.where(np.isfinite(energies), energies, np.inf)
    return grid[int(np.argmin(energies))], energies


def register(method, src, tgt, hp):
    call_args = _clouds(src, tgt)
    solve = _solver(method)
    call = jax.jit(lambda a, b: solve(a, b, hp))
    t0 = time.perf_counter()
    compiled = call.lower(*call_args).compile()
    compile_s = time.perf_counter() - t0
    res = jax.block_until_ready(compiled(*call_args))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        res = jax.block_until_ready(compiled(*call_args))
        times.append(time.perf_counter() - t0)
    return res, compile_s, float(np.median(times))


def bending_energy(f, lo, hi, n=60):
    """Midpoint-rule integral of |D^2 f|_F^2 over the box [lo, hi]."""
    g0 = lo[0] + (np.arange(n) + 0.5) / n * (hi[0] - lo[0])
    g1 = lo[1] + (np.arange(n) + 0.5) / n * (hi[1] - lo[1])
    pts = np.stack(np.meshgrid(g0, g1), -1).reshape(-1, 2).astype(np.float32)
    hess = jax.vmap(jax.hessian(lambda p: f(p[None])[0]))(jnp.asarray(pts))
    cell = (hi[0] - lo[0]) * (hi[1] - lo[1]) / n**2
    return float(jnp.sum(hess**2) * cell)


def metrics(f, src, tgt):
    warped_corners = np.asarray(f(src.corners.astype(np.float32)))
    corner_err = np.linalg.norm(warped_corners - tgt.corners, axis=1).mean() / UNIT
    sites = src.sites.astype(np.float32)
    ju = np.einsum("kga,ka->kg", np.asarray(f.jacobian(sites)), src.normals)
    ju /= np.linalg.norm(ju, axis=1, keepdims=True)
    ws = np.asarray(f(sites))
    nearest = np.argmin(((ws[:, None] - tgt.sites[None]) ** 2).sum(-1), axis=1)
    cosang = np.clip(np.sum(ju * tgt.normals[nearest], axis=1), -1, 1)
    normal_err = float(np.degrees(np.arccos(cosang)).mean())
    pad = 0.1 * (src.points.max(0) - src.points.min(0))
    energy = bending_energy(f, src.points.min(0) - pad, src.points.max(0) + pad)
    return dict(corner_error_units=float(corner_err), normal_angle_error_deg=normal_err,
                bending_energy_integral=energy)


def _warped_grid_lines(f, lo, hi, n_lines=12, n_samples=50):
    lines = []
    for t in np.linspace(0, 1, n_lines):
        s = np.linspace(0, 1, n_samples)
        for pts in (np.stack([lo[0] + t * (hi[0] - lo[0]) + 0 * s, lo[1] + s * (hi[1] - lo[1])], 1),
                    np.stack([lo[0] + s * (hi[0] - lo[0]), lo[1] + t * (hi[1] - lo[1]) + 0 * s], 1)):
            lines.append(np.asarray(f(pts.astype(np.float32))))
    return lines


def _draw(ax, outline, color, marker, warp=None, label=None, dashed=False):
    pts, sites, nrm = outline.points, outline.sites, outline.normals
    corners = outline.corners
    if warp is not None:
        pts = np.asarray(warp(pts.astype(np.float32)))
        corners = np.asarray(warp(outline.corners.astype(np.float32)))
        jac = np.asarray(warp.jacobian(sites.astype(np.float32)))
        nrm = np.einsum("kga,ka->kg", jac, nrm)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        sites = np.asarray(warp(sites.astype(np.float32)))
    ax.scatter(pts[:, 0], pts[:, 1], s=14, c=color, marker=marker, label=label, linewidths=1)
    ax.scatter(corners[:, 0], corners[:, 1], s=90, facecolors="none", edgecolors=color,
               linewidths=1.5)
    seg = np.stack([sites, sites + 0.012 * nrm], 1)
    for s in seg:
        ax.plot(s[:, 0], s[:, 1], color=color, lw=1, ls="--" if dashed else "-")


def figure(scenes, results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    labels = list(next(iter(results.values())).keys())
    fig, axes = plt.subplots(len(scenes), 2 + len(labels), figsize=(4.6 * (2 + len(labels)),
                                                                     4.8 * len(scenes)))
    for row, (name, (src, tgt)) in enumerate(scenes.items()):
        ax = axes[row]
        _draw(ax[0], src, "tab:red", "+", label="source")
        ax[0].set_title(f"{name}: source points and normals")
        _draw(ax[1], tgt, "tab:blue", "o", label="target", dashed=True)
        ax[1].set_title(f"{name}: target points and normals")
        pad = 0.15 * (src.points.max(0) - src.points.min(0))
        lo, hi = src.points.min(0) - pad, src.points.max(0) + pad
        for col, method in enumerate(labels, start=2):
            f = results[name][method]["f"]
            for line in _warped_grid_lines(f, lo, hi):
                ax[col].plot(line[:, 0], line[:, 1], color="0.8", lw=0.6)
            _draw(ax[col], tgt, "tab:blue", "o", dashed=True)
            _draw(ax[col], src, "tab:red", "+", warp=f)
            m = results[name][method]["metrics"]
            ax[col].set_title(f"{method}: corners {m['corner_error_units']:.2f} u, "
                              f"normals {m['normal_angle_error_deg']:.1f} deg, "
                              f"bend {m['bending_energy_integral']:.3g}", fontsize=9)
        for a in ax:
            a.set_aspect("equal")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    scenes = toys.fig2_scenes(unit=UNIT)
    tps_grid, tpsn_grid = grids(args.quick)
    variants = (("TPS-RPM", "TPS-RPM", tps_grid), ("TPSN-RPM", "TPSN-RPM", tpsn_grid),
                (f"TPSN-RPM beta={FIXED_BETA:g}", "TPSN-RPM", fixed_beta_grid(tpsn_grid, FIXED_BETA)))
    results, table, sweep = {}, [], []
    for name, (src, tgt) in scenes.items():
        results[name] = {}
        for label, method, grid in variants:
            t0 = time.perf_counter()
            best, energies = run_method(method, src, tgt, grid)
            grid_s = time.perf_counter() - t0
            res, compile_s, run_s = register(method, src, tgt, best)
            met = metrics(res.warp, src, tgt)
            own_bend = float(res.cost[1] if method == "TPS-RPM" else res.cost[2])
            results[name][label] = dict(f=res.warp, metrics=met)
            table.append(dict(scene=name, method=label, n_source=len(src.points),
                              n_target=len(tgt.points), best=best, grid_size=len(grid),
                              grid_seconds=grid_s, compile_s=compile_s, run_s=run_s,
                              own_bend_term=own_bend, energy=float(energies.min()), **met))
        for beta in (BETA_SWEEP if not args.quick else ()):
            best, _ = run_method("TPSN-RPM", src, tgt, fixed_beta_grid(tpsn_grid, beta))
            res, _, _ = register("TPSN-RPM", src, tgt, best)
            sweep.append(dict(scene=name, beta_final=beta, **metrics(res.warp, src, tgt)))
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    figure(scenes, results, os.path.join(HERE, "results", "fig2_toys.png"))
    lines = ["| scene | method | points src/tgt | corner error (units) | normal error (deg) | "
             "bending energy (integral) | own bend term | compile s | run ms | grid (size, s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['scene']} | {r['method']} | {r['n_source']}/{r['n_target']} | "
                     f"{r['corner_error_units']:.2f} | {r['normal_angle_error_deg']:.1f} | "
                     f"{r['bending_energy_integral']:.4g} | {r['own_bend_term']:.3g} | "
                     f"{r['compile_s']:.2f} | {r['run_s'] * 1e3:.1f} | "
                     f"{r['grid_size']}, {r['grid_seconds']:.1f} |")
    lines += ["", "TPSN-RPM with beta_final fixed (other parameters by lowest energy):", "",
              "| scene | beta_final | corner error (units) | normal error (deg) | bending energy |",
              "|---|---|---|---|---|"]
    for r in sweep:
        lines.append(f"| {r['scene']} | {r['beta_final']:g} | {r['corner_error_units']:.2f} | "
                     f"{r['normal_angle_error_deg']:.1f} | {r['bending_energy_integral']:.4g} |")
    text = "\n".join(lines)
    print(f"device: {jax.devices()[0].platform}, jax {jax.__version__}\n")
    print(text)
    for r in table:
        print(f"{r['scene']} {r['method']} chosen: {r['best']}")
    with open(os.path.join(HERE, "results", "fig2_toys.md"), "w") as fh:
        fh.write(text + "\n")
    with open(os.path.join(HERE, "results", "fig2_toys.json"), "w") as fh:
        json.dump(dict(platform=jax.devices()[0].platform, jax=jax.__version__, rows=table,
                       beta_sweep=sweep), fh, indent=2)


if __name__ == "__main__":
    main()
