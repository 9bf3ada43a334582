"""Figures: returned (never shown), drawing the data they are given."""

import matplotlib
import numpy as np
import pytest

import tpsn_jax as tj
import tpsn_jax.plot as tp
from tpsn_jax._src.trajectory import AffineMap


def _shift():
    return AffineMap(np.float32([[1.1, 0.0], [0.2, 0.9]]), np.float32([0.05, -0.02]))


def test_backend_is_non_interactive_and_figures_are_returned(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(12, 2)).astype(np.float32)
    warp = _shift()
    fig = tp.plot_warp_2d(x, np.asarray(warp(x)), warp, source_sites=x[:4],
                          source_normals=np.tile([[0.0, 1.0]], (4, 1)), target_sites=x[:3],
                          target_normals=np.tile([[1.0, 0.0]], (3, 1)),
                          correspondence=np.eye(12), path=tmp_path / "w.png", title="t")
    assert isinstance(fig, matplotlib.figure.Figure)
    assert matplotlib.get_backend().lower() in ("agg", "module://matplotlib_inline.backend_inline")
    assert (tmp_path / "w.png").stat().st_size > 5_000
    ax = fig.axes[0]
    # the warped source points are drawn where the warp sends them
    offsets = [c.get_offsets() for c in ax.collections if len(c.get_offsets()) == 12]
    assert any(np.allclose(o, np.asarray(warp(x)), atol=1e-6) for o in offsets)
    # a grid line is the warp of a straight line over the padded bounding box
    line = ax.lines[0].get_xydata()
    lo, hi = x.min(axis=0), x.max(axis=0)
    pad = 0.15 * (hi - lo + 1e-12)
    s = np.linspace(0.0, 1.0, len(line))
    straight = np.stack([np.full_like(s, lo[0] - pad[0]), lo[1] - pad[1] + s * (hi[1] - lo[1] + 2 * pad[1])], 1)
    np.testing.assert_allclose(line, np.asarray(warp(straight.astype(np.float32))), atol=1e-5)
    # the warped normals are J u, unit length: the quiver U, V of the source normals
    quiv = [c for c in ax.collections if isinstance(c, matplotlib.quiver.Quiver)]
    assert len(quiv) == 2
    ju = np.float32([[0.0, 1.0]]) @ np.asarray(warp.linear_dd).T
    ju /= np.linalg.norm(ju)
    np.testing.assert_allclose(np.stack([quiv[1].U, quiv[1].V], 1)[0] / np.hypot(quiv[1].U[0], quiv[1].V[0]),
                               ju[0], atol=1e-5)
    matplotlib.pyplot.close("all")


def test_clouds_3d_success_curves_and_registration():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(size=(10, 3)), rng.uniform(size=(8, 3))
    traj = np.tile(np.eye(4), (5, 1, 1))
    traj[:, :3, 3] = rng.uniform(size=(5, 3))
    fig = tp.plot_clouds_3d({"demo": a, "test": b}, trajectories={"path": traj})
    ax = fig.axes[0]
    assert len(ax.collections) == 2
    np.testing.assert_allclose(np.asarray(ax.lines[0].get_data_3d()).T, traj[:, :3, 3])
    fig = tp.plot_success_curves([0, 10, 20], {"tps-rpm": [1.0, 0.5, 0.0], "tpsn-rpm": [1, 1, 0.5]})
    np.testing.assert_allclose(fig.axes[0].lines[1].get_ydata(), [1, 1, 0.5])
    fig = tp.plot_registration(a, b, lambda p: p + 0.01)
    assert len(fig.axes) == 3
    matplotlib.pyplot.close("all")


def test_annealing_trace_plot_draws_the_trace():
    rng = np.random.default_rng(2)
    x = rng.uniform(size=(15, 2)).astype(np.float32)
    reg = tj.register(x, x * 1.1, method="tps-rpm", n_iter=4)
    fig = tp.plot_trace(reg.trace, title="trace")
    assert len(fig.axes) == 3
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), np.asarray(reg.trace.temp), rtol=1e-6)
    assert len(fig.axes[1].lines) == 3  # one per cost term
    with pytest.raises(ValueError, match="trace is None"):
        tp.plot_trace(None)
    matplotlib.pyplot.close("all")


def test_save_figure_is_atomic(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpsn_jax.plot import save_figure

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    save_figure(fig, tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 0
    with pytest.raises(ValueError):  # an unknown format: nothing is left behind
        save_figure(fig, tmp_path / "b.unknownformat")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]
    plt.close(fig)
