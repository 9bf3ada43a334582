"""Curved-table experiment (seed 000 §V-C): scene geometry, observation, metrics, physics, transfer.

Geometry is held against independent float64 computations written here
(numerical arc lengths, finite-difference normals, brute-force distances);
the registration tests check invariants (a rigidly tilted scene), not the
experiment's outcome.
"""

import os
import sys

import numpy as np
import pytest

from tpsn_jax._src import curved_scenes as cs
from tpsn_jax.sim import curved_table as ct

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))


# ---- table and layouts (float64 references) ------------------------------------------------------
@pytest.mark.parametrize("amp, per", [(0.0286, 0.3144), (0.0586, 0.20), (0.0, 0.3144)])
def test_developed_map_is_an_isometry_along_the_curved_direction(amp, per):
    table = cs.Table(amp, per)
    s = np.linspace(-0.3, 0.3, 20001)
    pts = table.developed_to_world(np.stack([np.full_like(s, 0.5), s], axis=1))
    length = np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))  # polyline length
    np.testing.assert_allclose(length, 0.6, rtol=1e-6)
    np.testing.assert_allclose(pts[:, 2], table.top + amp * np.cos(np.pi * (pts[:, 1] -
                                                                             table.crest_y) / per),
                               atol=1e-12)
    # x is untouched
    np.testing.assert_allclose(pts[:, 0], 0.5)


def test_table_normal_matches_finite_differences():
    table = cs.Table(0.0486, 0.25)
    y = np.linspace(-0.4, 0.1, 50)
    h = 1e-6
    dz = (table.height(y + h) - table.height(y - h)) / (2 * h)
    ref = np.stack([np.zeros_like(y), -dz, np.ones_like(y)], axis=1)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(table.normal(y), ref, atol=1e-8)
    np.testing.assert_allclose(table.tilt_deg(y), np.degrees(np.arccos(ref[:, 2])), atol=1e-6)


def test_draped_rope_keeps_its_link_length_and_lies_on_the_table():
    rng = np.random.default_rng(3)
    table = cs.Table(0.0586, 0.20)
    layout = cs.rope_layout(rng)
    assert np.allclose(cs.drape_rope(cs.Table(0.0), layout), layout)
    scene = cs.Scene("rope", table, cs.drape_rope(table, layout))
    nodes = cs.rope_nodes(scene)
    np.testing.assert_allclose(np.linalg.norm(np.diff(nodes, axis=0), axis=1), cs.ROPE_SEGMENT,
                               atol=1e-7)
    # every node's axis is a rope radius above the surface along the normal (depth_below is
    # the normal distance to first order: O(h^2 curvature) = 0.5 mm at most here)
    depth = ct.depth_below(table, nodes)
    np.testing.assert_allclose(-depth, cs.ROPE_RADIUS, atol=1e-4)
    yy = np.linspace(-0.6, 0.3, 900001)
    curve = np.stack([yy, table.height(yy)], axis=1)
    dist = np.array([np.min(np.linalg.norm(curve - p[1:], axis=1)) for p in nodes])
    np.testing.assert_allclose(dist, cs.ROPE_RADIUS, atol=2e-6)


def test_depth_below_matches_the_distance_to_the_sinusoid():
    """For points near the surface, the depth is the signed distance to the curve z(y) (brute
    force over a fine y grid), to first order in the distance."""
    table = cs.Table(0.0386, 0.25)
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.35, 0.05, 40)
    off = rng.uniform(-0.004, 0.004, 40)
    pts = np.stack([np.zeros(40), y, table.height(y)], axis=1) + off[:, None] * table.normal(y)
    yy = np.linspace(-0.5, 0.2, 700001)
    curve = np.stack([yy, table.height(yy)], axis=1)
    dist = np.array([np.min(np.linalg.norm(curve - p[1:], axis=1)) for p in pts])
    np.testing.assert_allclose(np.abs(ct.depth_below(table, pts)), dist, atol=1e-4)
    np.testing.assert_array_equal(np.sign(ct.depth_below(table, pts)), -np.sign(off))


# ---- observation ---------------------------------------------------------------------------------
def test_flat_observation_follows_the_papers_rules():
    scene = cs.Scene("rope", cs.Table(0.0), cs.rope_layout(np.random.default_rng(1)))
    obs = cs.observe(scene)
    assert obs.ambiguous == 0
    np.testing.assert_allclose(obs.normals, np.tile([0.0, 0.0, 1.0], (len(obs.normals), 1)),
                               atol=1e-9)
    np.testing.assert_allclose(obs.sites[:, 2], cs.TABLE_TOP, atol=1e-12)
    # every site (a voxel centroid of table points within 5 cm) lies within 5 cm + half a 6 cm
    # voxel's diagonal of the object; the sites are the 6 cm voxels of the selected table points
    d = np.linalg.norm(obs.sites[:, None] - obs.dense_points[None], axis=-1).min(axis=1)
    assert np.all(d <= 0.05 + 0.03 * np.sqrt(3))
    table = cs.table_cloud(scene, margin=0.11)
    near = np.linalg.norm(table[:, None] - obs.dense_points[None], axis=-1).min(axis=1) <= 0.05
    occupied = np.unique(np.floor((table[near] - table[near].min(0)) / 0.06), axis=0)
    assert len(obs.sites) == len(occupied)
    # object points: one per occupied 2.5 cm voxel of the dense cloud
    dense = obs.dense_points
    occupied = np.unique(np.floor((dense - dense.min(0)) / 0.025), axis=0)
    assert len(obs.points) == len(occupied)


def test_curved_observation_normals_follow_the_table():
    table = cs.Table(0.0286, 0.3144)
    scene = cs.Scene("towel", table, cs.towel_layout(np.random.default_rng(2), 0), 0)
    obs = cs.observe(scene)
    assert obs.ambiguous == 0
    cos = np.sum(obs.normals * table.normal(obs.sites[:, 1]), axis=1)
    # a 5 cm PCA window over a 16-degree sinusoid whose normal turns 1.6 deg/cm: on average
    # within a degree of the analytic normal, within 3 where the window is one-sided (at the
    # towel's edge, whose table points are occluded)
    err = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert err.mean() < 1.0 and err.max() < 3.0
    assert np.all(obs.normals[:, 2] > 0)  # towards the camera


def test_demonstrated_grasp_is_a_perpendicular_top_grasp():
    for demo in cs.rope_library(3) + cs.towel_demos():
        g = demo.poses[demo.grasp_index]
        np.testing.assert_allclose(g[:3, :3] @ g[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(g[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
        np.testing.assert_allclose(g[2, 3], cs.TABLE_TOP + cs.TIP_AHEAD + cs.TIP_CLEARANCE)
        m = ct.kinematic_metrics(demo.scene, g)
        assert m["angle_normal_deg"] < 1e-4 and m["grasp_error_m"] < 1e-9
        assert m["commanded_penetration_m"] == 0.0
        # the pre-grasp pose is 10 cm back along the approach
        np.testing.assert_allclose(demo.poses[0, :3, 3], g[:3, 3] - cs.APPROACH * g[:3, 2])


def test_commanded_penetration_of_a_vertical_grasp_on_a_slope():
    """A vertical grasp whose closing axis runs up a slope of angle t: the uphill finger's outer
    bottom corner is (gap/2 + 2 * thickness) * tan(t) higher than the tool point's footprint."""
    table = cs.Table(0.0586, 0.3144)
    y = table.crest_y + 0.3144 / 2  # the steepest point
    t = np.arctan(abs(table.slope(y)))
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # x_tool = y
    pose[:3, 3] = [0.55, y, table.height(y) + cs.TIP_AHEAD + cs.TIP_CLEARANCE]
    m = ct.kinematic_metrics(cs.Scene("towel", table, cs.towel_layout(None, 0), 0), pose)
    lateral = cs.FINGER_GAP / 2 + 2 * cs.FINGER_HALF[0]
    yc = y + lateral * np.sign(table.slope(y))  # the uphill side
    expect = (table.height(yc) - (pose[2, 3] - cs.TIP_AHEAD)) * table.normal(yc)[2]
    np.testing.assert_allclose(m["commanded_penetration_m"], expect, rtol=1e-9)
    np.testing.assert_allclose(m["angle_normal_deg"], np.degrees(t), atol=0.05)
    assert m["angle_vertical_deg"] < 1e-6


# ---- physics -------------------------------------------------------------------------------------
def test_demonstrations_replayed_on_their_own_scenes_succeed_in_mujoco():
    rope = cs.rope_library(1)[0]
    out = ct.simulate([rope.scene], rope.poses[None], rope.close_index, nthread=1)
    assert out["finite"][0] and out["reached"][0] and out["held"][0]
    assert out["lift_m"][0] > 0.08 and out["penetration_m"][0] < 1e-3
    towels = cs.towel_demos()
    out = ct.simulate([d.scene for d in towels], np.stack([d.poses for d in towels]),
                      towels[0].close_index, nthread=1)
    assert np.all(out["reached"]) and np.all(out["pinch"]) and np.all(out["feasible"])


def test_a_vertical_approach_is_blocked_by_a_slope_where_a_perpendicular_one_reaches():
    table = cs.Table(0.0586, 0.3144)
    y = table.crest_y + 0.3144 / 2
    s = table.arc_of_y(y)
    scene = cs.Scene("towel", table, np.array([0.55, s - 0.21 + 0.015, 0.0, 0.30, 0.42]), 0)
    _, dev, _ = cs.grasp_targets(scene)
    closing = np.array([0.0, 1.0])  # across the slope
    perp = np.eye(4)
    perp[:3, :3] = cs.developed_frame(table, dev[0], closing)
    perp[:3, 3] = table.developed_to_world(dev[0], cs.TIP_AHEAD + cs.TIP_CLEARANCE)
    vert = perp.copy()
    vert[:3, :3] = cs.developed_frame(cs.Table(0.0), dev[0], closing)
    poses = np.stack([cs.grasp_trajectory(perp), cs.grasp_trajectory(vert)])
    close = cs.PHASES[0] + cs.PHASES[1]
    out = ct.simulate([scene, scene], poses, close, nthread=1)
    assert out["reached"][0] and not out["reached"][1]
    # the commanded pose puts the uphill finger ~1.5 cm into the table; the compliant gripper
    # stops short by most of it (a little is taken by the wrist's compliance, ~1 deg)
    pen = ct.kinematic_metrics(scene, vert)["commanded_penetration_m"]
    assert pen > 0.012 and out["shortfall_m"][1] > 0.5 * pen
    assert np.all(out["penetration_m"] < 0.003)  # the table stops the fingers


# ---- selection and transfer (JAX) ----------------------------------------------------------------
def test_bank_selects_the_demonstration_a_test_scene_copies():
    demos = ct.demonstrations("rope", 5)
    obs = [cs.observe(d.scene) for d in demos]
    sel = ct.select_demos(obs, [obs[3], obs[1]])
    assert list(sel["index"]) == [3, 1]
    assert sel["cost"].shape == (2, 5) and np.all(sel["select_s"] > 0)


def _tilted(obs, angle, centre):
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    move = lambda p: (p - centre) @ rot.T + centre
    return cs.Observation(move(obs.points), move(obs.sites), obs.normals @ rot.T, 0,
                          move(obs.dense_points)), rot


@pytest.mark.parametrize("method", ["tpsn-rpm", "tps-rpm"])
def test_a_rigidly_tilted_scene(method):
    """Tilt a flat rope scene rigidly by 15 degrees (table normals included).  TPSN-RPM recovers
    the rotation: its approach turns with the table.  The rope points lie in a plane, so TPS-RPM
    cannot see the tilt of the plane's normal: its approach stays within a few degrees of the
    demonstration's vertical (the rotation prior fixes the unobserved column)."""
    demo = cs.rope_library(1, seed=4)[0]
    obs = cs.observe(demo.scene)
    centre = obs.points.mean(axis=0)
    test, rot = _tilted(obs, np.radians(15.0), centre)
    pad = ct.Padded([obs, test])
    hp = {k: np.array([v]) for k, v in ct.grids("toy")[method][0].items()}
    warped, _ = ct.transfer(method, pad.take([0]), pad.take([1]), demo.poses[None], hp)
    g = warped[0, demo.grasp_index]
    want = rot @ demo.poses[demo.grasp_index, :3, 2]
    angle = np.degrees(np.arccos(np.clip(g[:3, 2] @ want, -1, 1)))
    expect_pos = rot @ (demo.poses[demo.grasp_index, :3, 3] - centre) + centre
    if method == "tpsn-rpm":
        assert angle < 1.5
        assert np.linalg.norm(g[:3, 3] - expect_pos) < 0.003
    else:
        assert angle > 12.0  # ~15 degrees away from the tilted table's normal
        assert np.degrees(np.arccos(-g[2, 2])) < 3.0


# ---- benchmark rendering -------------------------------------------------------------------------
def test_toy_run_and_benchmark_outputs(tmp_path):
    import curved_table as bench

    res = ct.run("towel", "toy", methods=("tps-rpm",), variants=False, time_single=False)
    assert res["ambiguous_normals"] == 0
    assert len([r for r in res["records"] if r["variant"] == "protocol"]) == 2
    assert all("success" in r for r in res["records"])
    flat = [r for r in res["records"] if r["amplitude"] == 0.0][0]
    assert flat["angle_normal_deg"] < 5.0
    bench.save_episodes(res, str(tmp_path))
    again = bench.load_episodes(str(tmp_path), "towel")
    text = bench.render({"towel": again}, str(tmp_path))
    assert "TPS-RPM" in text
    for name in ("summary.json", "curved_table.md", "success_vs_amplitude.png",
                 "fig6_approach.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_bad_arguments_raise_naming_them():
    demo = cs.rope_library(1)[0]
    with pytest.raises(ValueError, match="task"):
        ct.run("cloth", "toy")
    with pytest.raises(ValueError, match="mode"):
        ct.run("rope", "huge")
    with pytest.raises(ValueError, match="methods"):
        ct.run("rope", "toy", methods=("icp",))
    pad = ct.Padded([cs.observe(demo.scene)])
    with pytest.raises(ValueError, match="method"):
        ct.transfer("icp", pad.take([0]), pad.take([0]), demo.poses[None], {})
    with pytest.raises(ValueError, match="rot_prior"):
        ct.transfer("tps-rpm", pad.take([0]), pad.take([0]), demo.poses[None],
                    {"bend_final": np.array([1e-3])}, rot_prior="none")
    with pytest.raises(ValueError, match="batch size"):
        ct.transfer("tps-rpm", pad.take([0]), pad.take([0]), np.stack([demo.poses] * 2),
                    {"bend_final": np.array([1e-3])})
    with pytest.raises(ValueError, match="poses_bw44"):
        ct.simulate([demo.scene], demo.poses, demo.close_index)
    with pytest.raises(ValueError, match="close_index"):
        ct.simulate([demo.scene], demo.poses[None], 0)
