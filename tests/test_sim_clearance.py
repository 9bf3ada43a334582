"""The hole clearance as a parameter of the insertion scene: walls, fit, observation, success."""

import pathlib

import numpy as np
import pytest

from tpsn_jax.sim import insertion, model

pytestmark = pytest.mark.timeout(240)

CLEARANCES = (0.001, 0.0025, 0.005, 0.01, 0.02)


def _pad_geoms(m):
    import mujoco

    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "right_pad")
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]


def test_default_clearance_is_the_shipped_scene():
    assert model.HOLE_CLEARANCE == 0.0025 and insertion.DEFAULT_TASK.clearance == 0.0025
    assert model.build_mjcf(hole_clearance=0.0025) == model.model_path().read_text()
    assert insertion.Task(clearance=0.0025) == insertion.DEFAULT_TASK
    assert insertion.DEFAULT_TASK.hole_half == model.HOLE_HALF
    assert insertion.DEFAULT_TASK.lateral_tol == insertion.LATERAL_TOL


@pytest.mark.parametrize("clearance", CLEARANCES)
def test_hole_walls_are_where_the_clearance_says(clearance):
    """Independent check from the compiled geoms: inner faces at +-(1 cm + c), outer at 6 cm."""
    m = model.load_model(hole_clearance=clearance)
    geoms = _pad_geoms(m)
    assert len(geoms) == 4
    pos, size = m.geom_pos[geoms], m.geom_size[geoms]
    lo, hi = pos - size, pos + size  # boxes are axis-aligned in the pad's frame
    half = 0.01 + clearance
    # the opening: the square |x|, |y| < half is free of every wall, and each wall touches it
    inner = []
    for a, b in zip(lo, hi):
        if a[0] >= half - 1e-9:
            inner.append(a[0])
        elif b[0] <= -half + 1e-9:
            inner.append(-b[0])
        elif a[1] >= half - 1e-9:
            inner.append(a[1])
        elif b[1] <= -half + 1e-9:
            inner.append(-b[1])
        else:
            pytest.fail(f"a wall {a}..{b} reaches into the {half} m opening")
    np.testing.assert_allclose(inner, half, atol=2e-5)  # the MJCF writes sizes to 10 um
    np.testing.assert_allclose(np.min(lo[:, :2]), -0.06, atol=1e-9)
    np.testing.assert_allclose(np.max(hi[:, :2]), 0.06, atol=1e-9)
    np.testing.assert_allclose(lo[:, 2], -0.01) and np.testing.assert_allclose(hi[:, 2], 0.01)
    area = np.prod((hi - lo)[:, :2], axis=1).sum()  # the walls tile the pad minus the hole
    np.testing.assert_allclose(area, 0.12 ** 2 - (2 * half) ** 2, rtol=2e-3)
    # the observed hole corners are the opening's corners
    obs = insertion.scene_observation(0.05, (0.003, -0.002), insertion.Task(clearance=clearance))
    a, b = obs.groups["hole"]
    rel = obs.points[a:b] - obs.hole_centre
    np.testing.assert_allclose(np.abs(rel), [[half, half, 0.01]] * 8, atol=1e-12)


@pytest.mark.parametrize("clearance", CLEARANCES)
def test_the_needle_fits_and_touches_a_wall_only_beyond_the_clearance(clearance):
    """A vertical needle through the hole has no contact within the clearance, one beyond it."""
    import mujoco

    m = model.load_model(hole_clearance=clearance)
    d = mujoco.MjData(m)
    pads = set(_pad_geoms(m))
    needle = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "needle_geom")
    centre = np.asarray(model.RIGHT_PAD_CENTRE)

    def touches(dx, dy):
        d.qpos[:] = m.qpos0
        d.qpos[7:10] = centre + [dx, dy, 0.0]  # the needle's free joint, upright
        d.qpos[10:14] = [1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(m, d)
        return any({int(c.geom1), int(c.geom2)} & pads and needle in (c.geom1, c.geom2)
                   for c in d.contact[:d.ncon])

    inside = clearance - 2e-4
    for dx, dy in ((0, 0), (inside, 0), (-inside, 0), (0, inside), (0, -inside),
                   (inside, -inside)):
        assert not touches(dx, dy), (dx, dy)
    beyond = clearance + 5e-4
    for dx, dy in ((beyond, 0), (-beyond, 0), (0, beyond), (0, -beyond)):
        assert touches(dx, dy), (dx, dy)


def test_success_and_reasons_follow_the_clearance():
    """A needle through the hole 5 mm off-axis succeeds at 10 mm clearance only."""
    args = dict(finite=np.array(True), peak_speed=np.array(1.0), grasped=np.array(True),
                depth=np.array(0.03), top_depth=np.array(0.05), lateral=np.array(0.005),
                angle=np.array(0.0))
    wide, narrow = insertion.Task(clearance=0.01), insertion.Task(clearance=0.001)
    assert insertion.REASONS[int(insertion.classify(**args, task=wide))] == "success"
    assert insertion.classify(**args, task=narrow) != 0
    assert wide.lateral_tol == pytest.approx(0.011) and narrow.hole_half == pytest.approx(0.011)


@pytest.mark.parametrize("bad", [0.0, -0.001, float("nan"), 0.05, "1mm"])
def test_bad_clearance_is_a_value_error_naming_it(bad):
    with pytest.raises(ValueError, match="clearance"):
        insertion.Task(clearance=bad)
    if not isinstance(bad, str):
        with pytest.raises(ValueError, match="hole_clearance"):
            model.build_mjcf(hole_clearance=bad)


def test_the_unwarped_demo_inserts_at_every_clearance():
    """The demo's own trajectory succeeds in C MuJoCo at each clearance of the sweep."""
    import jax.numpy as jnp

    from tpsn_jax.sim import mujoco_physics

    demo = insertion.demonstration()
    chain = insertion.build_model().chain
    q, _, _ = insertion.inverse_kinematics(chain, jnp.asarray(demo.poses, jnp.float32))
    q = np.asarray(q)[None]
    for clearance in CLEARANCES:
        task = insertion.Task(clearance=clearance)
        out = mujoco_physics.simulate_batch(model.load_model(hole_clearance=clearance), q,
                                            np.zeros((1, 3)), demo.grasp_step, task)
        assert bool(out.success[0]), (clearance, insertion.failure_reason(out))
        assert out.lateral[0] < task.lateral_tol and out.depth[0] > insertion.MIN_DEPTH


_SWEEP = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "results" / \
    "insertion_clearance"
_FOLDERS = sorted(f.name for f in _SWEEP.glob("*mm") if (f / "episodes.json.gz").exists())


@pytest.mark.parametrize("name", [
    n if n.endswith("_2.5mm") else pytest.param(n, marks=pytest.mark.slow) for n in _FOLDERS])
def test_the_committed_sweep_tables_come_from_their_episodes(name):
    """A committed (variant, clearance) folder's tables recompute from its episodes (the
    default clearance's in the default suite, the others ``slow``)."""
    import json

    from tpsn_jax.sim import experiment

    where = _SWEEP / name
    data = experiment.load_records(where / "episodes.json.gz")
    c = float(name.rsplit("_", 1)[1][:-2]) / 1000
    assert data["task"]["clearance"] == pytest.approx(c), name
    assert ("compliance" in data["task"]) == name.startswith("compliant"), name
    tables = experiment.tables_from_records(data)
    for protocol in ("per-offset", "held-out"):
        committed = json.loads((where / f"table1_{protocol}.json").read_text())
        for method, e in committed["methods"].items():
            got = tables[protocol]["methods"][method]
            assert got["success_by_offset"] == e["success_by_offset"], (name, method)
            assert (got["settings_succeeding_by_offset"]
                    == e["settings_succeeding_by_offset"]), (name, method)
