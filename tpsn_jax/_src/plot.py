"""Matplotlib figures of registrations (optional: imported only when plotting)."""

from __future__ import annotations

import numpy as np


def _warped_grid(warp, lo, hi, z, n_lines=11, n_samples=60):
    """Polylines of a regular grid in the xy plane at height ``z``, warped."""
    lines = []
    for t in np.linspace(0.0, 1.0, n_lines):
        s = np.linspace(0.0, 1.0, n_samples)
        for pts in (np.stack([lo[0] + t * (hi[0] - lo[0]) + 0 * s, lo[1] + s * (hi[1] - lo[1])], 1),
                    np.stack([lo[0] + s * (hi[0] - lo[0]), lo[1] + t * (hi[1] - lo[1]) + 0 * s], 1)):
            if z is not None:
                pts = np.concatenate([pts, np.full((len(pts), 1), z)], axis=1)
            lines.append(np.asarray(warp(pts.astype(np.float32))))
    return lines


def plot_registration(source, target, warp, *, path=None, title="registration"):
    """Three panels (xy projection): the clouds, the warped source, the warped grid.

    Args:
      source: ``(n, d)`` source cloud.
      target: ``(m, d)`` target cloud.
      warp: callable ``(k, d) -> (k, d)`` (e.g. ``result.f``).
      path: where to save a PNG (None: do not save).
      title: figure title.

    Returns:
      The matplotlib ``Figure``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    src = np.asarray(source)
    tgt = np.asarray(target)
    warped = np.asarray(warp(src.astype(np.float32)))
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    axes[0].scatter(src[:, 0], src[:, 1], s=8, c="tab:blue", label="source")
    axes[0].scatter(tgt[:, 0], tgt[:, 1], s=8, c="tab:red", marker="x", label="target")
    axes[0].set_title("before")
    axes[1].scatter(warped[:, 0], warped[:, 1], s=8, c="tab:blue", label="warped source")
    axes[1].scatter(tgt[:, 0], tgt[:, 1], s=8, c="tab:red", marker="x", label="target")
    axes[1].set_title("after")
    lo, hi = src.min(axis=0), src.max(axis=0)
    z = float(np.median(src[:, 2])) if src.shape[1] == 3 else None
    for line in _warped_grid(warp, lo, hi, z):
        axes[2].plot(line[:, 0], line[:, 1], lw=0.6, c="0.4")
    axes[2].scatter(warped[:, 0], warped[:, 1], s=4, c="tab:blue")
    axes[2].set_title("warped grid")
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
