"""Point residual vs bending coefficient for both spline kernels (why r^3 is scaled by l^(d-1)).

With known correspondences, fits of the insertion scene (demo -> pad moved 10
and 20 cm) and of a smooth random warp of a 0.3 m cloud, for every bend
coefficient ``lambda`` in 1e-8 ... 1:

* ``TPS (-r)``: :func:`tpsn_jax.fit_tps` (``lambda`` in its units, length);
* ``r^3, raw lambda``: the cubic spline with ``lambda`` multiplying ``c^T S c``
  directly (the reference code's convention);
* ``r^3, lambda l^2``: :func:`tpsn_jax.fit_tpsn` as shipped (``lambda`` times
  ``l^(d-1)``, ``l`` the cloud's RMS radius).

The RMS point residual (mm) shows where each kernel goes from interpolating to
affine: the grids of the insertion experiment must span that range for both.

Usage: ``python benchmarks/bend_units.py``; writes
``benchmarks/results/bend_units.{md,json,png}``.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np

import tpsn_jax as tj
from tpsn_jax._src import normals
from tpsn_jax.sim import insertion

HERE = os.path.dirname(os.path.abspath(__file__))
LAMBDAS = 10.0 ** np.arange(-8, 1)


def scenes():
    x = insertion.scene_observation(0.0).points
    out = {f"insertion, pad moved {o * 100:g} cm": (x, insertion.scene_observation(o).points)
           for o in (0.1, 0.2)}
    rng = np.random.default_rng(0)
    c = rng.uniform(0.0, 0.3, (60, 3))
    out["smooth warp of a 0.3 m cloud"] = (c, c + 0.03 * np.sin(8.0 * c[:, [1, 2, 0]]))
    return out


def main():
    jax.config.update("jax_enable_x64", True)
    empty = np.zeros((0, 3))
    rows = []
    for name, (x, y) in scenes().items():
        scale = float(normals.bend_scale(x, np.ones(len(x), bool)))
        for lam in LAMBDAS:
            rms = lambda f: float(np.sqrt(np.mean(np.sum((np.asarray(f(x)) - y) ** 2, axis=1))))
            tps = rms(tj.fit_tps(x, y, bend_coef=lam))
            raw = rms(tj.fit_tpsn(x, y, empty, empty, empty, bend_coef=lam / scale))
            scaled = rms(tj.fit_tpsn(x, y, empty, empty, empty, bend_coef=lam))
            rows.append(dict(scene=name, bend=float(lam), l_squared=scale, tps_mm=1e3 * tps,
                             cubic_raw_mm=1e3 * raw, cubic_scaled_mm=1e3 * scaled))
    lines = ["RMS point residual (mm) of known-correspondence fits vs the bend coefficient:", "",
             "| scene | l^2 (m^2) | bend | TPS (-r) | r^3, raw bend | r^3, bend x l^2 (shipped) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['l_squared']:.4f} | {r['bend']:.0e} | "
                     f"{r['tps_mm']:.3f} | {r['cubic_raw_mm']:.3f} | {r['cubic_scaled_mm']:.3f} |")
    text = "\n".join(lines)
    print(text)
    out = os.path.join(HERE, "results")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "bend_units.md"), "w") as fh:
        fh.write(text + "\n")
    with open(os.path.join(out, "bend_units.json"), "w") as fh:
        json.dump(rows, fh, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    names = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4))
    for ax, name in zip(axes, names):
        rs = [r for r in rows if r["scene"] == name]
        lam = [r["bend"] for r in rs]
        for key, label, style in (("tps_mm", "TPS (-r)", "-o"), ("cubic_raw_mm", "r^3, raw", ":s"),
                                  ("cubic_scaled_mm", "r^3, x l^2", "--^")):
            ax.loglog(lam, np.maximum([r[key] for r in rs], 1e-6), style, label=label)
        ax.axvspan(1e-4, 1e-2, color="0.9", label="insertion grid")
        ax.set_xlabel("bend coefficient")
        ax.set_ylabel("RMS residual (mm)")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "bend_units.png"), dpi=100)


if __name__ == "__main__":
    main()
