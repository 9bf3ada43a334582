"""Matplotlib figures of registrations (optional: imported only when plotting)."""

from __future__ import annotations

import os

import numpy as np


def save_figure(fig, path, dpi: int = 110):
    """Writes ``fig`` to ``path`` atomically: a temporary file beside it, then a rename.

    A file-like ``path`` is written directly.  The figure stays open.
    """
    if not isinstance(path, (str, os.PathLike)):
        fig.savefig(path, dpi=dpi)
        return
    path = os.fspath(path)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext or '.png'}"
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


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
        save_figure(fig, path, dpi=110)
    return fig


def _plt():
    """pyplot on a non-interactive backend unless one was chosen (nothing pops up headless)."""
    import matplotlib

    if "matplotlib.pyplot" not in __import__("sys").modules:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _axes(ax, projection=None, figsize=(6, 5)):
    plt = _plt()
    if ax is not None:
        return ax.figure, ax
    fig = plt.figure(figsize=figsize)
    return fig, fig.add_subplot(1, 1, 1, projection=projection)


def _np(a):
    return None if a is None else np.asarray(a, dtype=float)


def plot_warp_2d(source, target, warp, *, source_sites=None, source_normals=None,
                 target_sites=None, target_normals=None, correspondence=None, ax=None,
                 n_lines=13, normal_length=None, title=None, path=None):
    """A 2-D registration in the style of the paper's Fig. 1-2.

    Draws the warped grid over the source's bounding box, the target points
    (red crosses) and normals, the warped source points (blue) and the warped
    source normals ``J_f(s) u`` (unit length), and, if given, the strongest
    correspondence of each source point (grey segments, alpha = its mass).

    Args:
      source: ``(n, 2)`` source points.
      target: ``(m, 2)`` target points.
      warp: a callable ``(k, 2) -> (k, 2)`` (a spline, a ``Registration``'s
        ``transform`` or ``warp``).
      source_sites, source_normals: ``(k, 2)`` source normals to warp.
      target_sites, target_normals: ``(k', 2)`` target normals to draw.
      correspondence: ``(n, m)`` soft correspondence to draw.
      ax: matplotlib axes to draw on (default: a new figure).
      n_lines: grid lines per axis.
      normal_length: drawn normal length (default 4% of the extent).
      title: axes title.
      path: save a PNG there (optional).

    Returns:
      The matplotlib ``Figure``.
    """
    from tpsn_jax._src.trajectory import warp_jacobian

    src, tgt = _np(source), _np(target)
    fig, ax = _axes(ax)
    lo, hi = src.min(axis=0), src.max(axis=0)
    pad = 0.15 * (hi - lo + 1e-12)
    for line in _warped_grid(warp, lo - pad, hi + pad, None, n_lines=n_lines):
        ax.plot(line[:, 0], line[:, 1], lw=0.5, c="0.75", zorder=0)
    warped = np.asarray(warp(src.astype(np.float32)))
    ext = float(np.max(np.ptp(np.concatenate([src, tgt]), axis=0)))
    length = 0.04 * ext if normal_length is None else normal_length
    if correspondence is not None:
        corr = np.asarray(correspondence)
        best = np.argmax(corr, axis=1)
        mass = corr[np.arange(len(src)), best]
        top = mass.max() if mass.size and mass.max() > 0 else 1.0
        for i, j in enumerate(best):
            if mass[i] > 0:
                ax.plot([warped[i, 0], tgt[j, 0]], [warped[i, 1], tgt[j, 1]], c="0.3",
                        lw=0.6, alpha=float(mass[i] / top))
    ax.scatter(tgt[:, 0], tgt[:, 1], s=18, c="tab:red", marker="x", label="target", zorder=3)
    ax.scatter(warped[:, 0], warped[:, 1], s=10, c="tab:blue", label="warped source", zorder=4)
    if target_sites is not None and target_normals is not None:
        ts, tv = _np(target_sites), _np(target_normals)
        ax.quiver(ts[:, 0], ts[:, 1], tv[:, 0] * length, tv[:, 1] * length, color="tab:red",
                  angles="xy", scale_units="xy", scale=1, width=0.003, alpha=0.6)
    if source_sites is not None and source_normals is not None:
        ss, su = _np(source_sites).astype(np.float32), _np(source_normals).astype(np.float32)
        jac = np.asarray(warp_jacobian(warp, ss)) if not hasattr(warp, "jacobian") else np.asarray(
            warp.jacobian(ss))
        wu = np.einsum("kga,ka->kg", jac, su)
        wu /= np.maximum(np.linalg.norm(wu, axis=1, keepdims=True), 1e-12)
        ws = np.asarray(warp(ss))
        ax.quiver(ws[:, 0], ws[:, 1], wu[:, 0] * length, wu[:, 1] * length, color="tab:blue",
                  angles="xy", scale_units="xy", scale=1, width=0.003)
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    return _finish(fig, ax, title, path)


def plot_clouds_3d(clouds, *, trajectories=None, ax=None, title=None, path=None, size=6):
    """3-D scatter of named clouds and polylines of named trajectories.

    Args:
      clouds: ``{name: (n, 3) points}`` (or a list, named ``cloud 0``, ...).
      trajectories: ``{name: (t, 3) positions}`` (or ``(t, 4, 4)`` poses).
      ax: a 3-D matplotlib axes (default: a new figure).
      title, path: axes title; save a PNG there (optional).
      size: marker size.

    Returns:
      The matplotlib ``Figure``.
    """
    if not isinstance(clouds, dict):
        clouds = {f"cloud {i}": c for i, c in enumerate(clouds)}
    fig, ax = _axes(ax, projection="3d", figsize=(7, 6))
    for name, pts in clouds.items():
        p = _np(pts)
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=size, label=name)
    for name, traj in (trajectories or {}).items():
        t = _np(traj)
        if t.ndim == 3:
            t = t[:, :3, 3]
        ax.plot(t[:, 0], t[:, 1], t[:, 2], lw=2, label=name)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=8)
    return _finish(fig, ax, title, path)


def plot_success_curves(offsets, success, *, ax=None, xlabel="offset [cm]", title=None,
                        path=None):
    """Success rate against offset, one line per method (the paper's Fig. 5).

    Args:
      offsets: ``(o,)`` offsets (x axis, any unit named by ``xlabel``).
      success: ``{method: (o,) success rates in [0, 1]}``.

    Returns:
      The matplotlib ``Figure``.
    """
    fig, ax = _axes(ax, figsize=(6, 4))
    off = _np(offsets)
    for name, rates in success.items():
        ax.plot(off, np.asarray(rates, float), marker="o", label=name)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _finish(fig, ax, title, path)


def _finish(fig, ax, title, path):
    """Titles ``ax``, saves ``fig`` as a PNG when ``path`` is given, returns ``fig``."""
    if title:
        ax.set_title(title)
    if path is not None:
        save_figure(fig, path, dpi=110)
    return fig


def plot_trace(trace, *, title=None, path=None):
    """Annealing trace: the schedules and the cost terms per outer iteration (log scale).

    Args:
      trace: an :class:`~tpsn_jax.RPMTrace` or :class:`~tpsn_jax.TPSNTrace`
        (a ``Registration``'s or result's ``.trace``).

    Returns:
      The matplotlib ``Figure`` (one panel of schedules, one of cost terms,
      one of Sinkhorn errors).
    """
    plt = _plt()
    if trace is None:
        raise ValueError("trace is None: known-correspondence fits have no annealing trace")
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    fields = trace._asdict()
    t = np.arange(len(np.asarray(fields["temp"])))
    for name in ("temp", "bend", "normal_temp", "beta"):
        if name in fields:
            axes[0].semilogy(t, np.maximum(np.asarray(fields[name], float), 1e-30), label=name)
    axes[0].set_title("schedules")
    cost = np.asarray(fields["cost"], float)
    for j in range(cost.shape[-1]):
        axes[1].semilogy(t, np.maximum(np.abs(cost[:, j]), 1e-30), label=f"term {j}")
    axes[1].set_title("cost terms")
    for name in ("sinkhorn_error", "normal_sinkhorn_error"):
        if name in fields:
            axes[2].semilogy(t, np.maximum(np.asarray(fields[name], float), 1e-30), label=name)
    axes[2].set_title("Sinkhorn column error")
    for ax in axes:
        ax.set_xlabel("outer iteration")
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path, dpi=110)
    return fig
