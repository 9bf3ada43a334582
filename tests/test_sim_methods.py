"""The sim's one method table: names, dispatch, hyper-parameter names, old result files."""

import copy
import json
import pathlib

import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax.sim import curved_table, experiment, methods, tuning

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_names_are_the_cores_and_every_grid_uses_the_table():
    from tpsn_jax._src import config as core

    assert set(methods.METHODS) <= set(core.METHODS)
    assert set(methods.LABELS) == set(methods.DEFAULTS) == set(methods.HYPER) == set(
        methods.METHODS)
    for m in methods.METHODS:
        allowed = set(methods.POINT_HYPER) | set(methods.HYPER[m])
        assert set(methods.DEFAULTS[m]) <= allowed, m
    for grid in (experiment.grids("full"), experiment.grids("toy"), curved_table.grids("full"),
                 tuning.BOUNDS):
        assert set(grid) <= set(methods.METHODS)
        for m, settings in grid.items():
            keys = set(settings) if isinstance(settings, dict) else set().union(*settings)
            assert keys <= set(methods.POINT_HYPER) | set(methods.HYPER[m]), (m, keys)
    with pytest.raises(ValueError, match="method must be one of"):
        methods.check("tps_rpm")


def test_register_dispatches_to_the_core_calls():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(12, 3)).astype(np.float32) * 0.1
    y = x + np.float32(0.01) * rng.normal(size=x.shape).astype(np.float32)
    u = rng.normal(size=(12, 3)).astype(np.float32)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    kw = dict(n_iter=3)
    src, tgt = tj.Cloud.create(x, u), tj.Cloud.create(y, u)
    direct = {"tps-rpm": tj.tps_rpm(x, y, **kw),
              "tps-rpm-then-tpsn": tj.tps_rpm_then_tpsn(src, tgt, beta=1e-2, **kw),
              "tps-rpma": tj.tps_rpma(src, tgt, eps=0.01, **kw),
              "tpsn-rpm": tj.tpsn_rpm(src, tgt, **kw)}
    extra = {"tps-rpm-then-tpsn": dict(beta=1e-2), "tps-rpma": dict(eps=0.01)}
    for m, res in direct.items():
        f = methods.register(m, x, y, x, u, y, u, **kw, **extra.get(m, {}))
        np.testing.assert_array_equal(np.asarray(f(x)), np.asarray(res.warp(x)), err_msg=m)
    with pytest.raises(ValueError, match="y_normals"):
        methods.register("tps-rpma", x, y)
    with pytest.raises(ValueError, match="normal_weights"):
        methods.register("tps-rpm", x, y, normal_weights=np.ones(12))


def test_weighted_tpsn_rpm_takes_concrete_weights_closed_over_by_a_jitted_caller():
    """As the learned-weight evaluation calls it: the weights are a constant of the jit."""
    import jax

    rng = np.random.default_rng(1)
    x = rng.normal(size=(10, 3)).astype(np.float32) * 0.1
    u = rng.normal(size=(10, 3)).astype(np.float32)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = jax.numpy.full((10,), 1.5, jax.numpy.float32)
    negative = -w

    def warp(weights):
        return jax.jit(lambda y: methods.register("tpsn-rpm", x, y, x, u, y, u, n_iter=2,
                                                  normal_weights=weights,
                                                  grad_mode="remat")(x))

    with pytest.raises(ValueError, match="normal_weights must be >= 0"):
        warp(negative)(x)
    out = np.asarray(warp(w)(x + 0.01))
    assert out.shape == x.shape and np.all(np.isfinite(out))


def test_old_underscored_names_in_result_files_are_converted_on_load():
    old = {"grids": {"tps_rpm": [{"bend_final": 1e-3}], "tpsn_rpm_x": []},
           "records": [{"method": "tps_rpm_then_tpsn", "reason": "tps_rpma"}],
           "methods": ["tpsn_rpm", "tps-rpm"], "n": 3,
           "timing": {"protocol/tps_rpma": 1.0, "a/b": 2.0}}
    keep = copy.deepcopy(old)
    new = methods.canonical_names(old)
    assert old == keep  # the input is not modified
    assert new == {"grids": {"tps-rpm": [{"bend_final": 1e-3}], "tpsn_rpm_x": []},
                   "records": [{"method": "tps-rpm-then-tpsn", "reason": "tps-rpma"}],
                   "methods": ["tpsn-rpm", "tps-rpm"], "n": 3,
                   "timing": {"protocol/tps-rpma": 1.0, "a/b": 2.0}}


def test_the_committed_insertion_grid_still_gives_its_committed_tables():
    """``episodes.json.gz`` was written with the old names; its tables are the committed ones."""
    folder = ROOT / "benchmarks" / "results" / "insertion"
    data = experiment.load_records(folder / "episodes.json.gz")
    assert set(data["grids"]) == set(methods.METHODS)
    assert {r["method"] for r in data["records"]} == set(methods.METHODS)
    tables = experiment.tables_from_records(data)
    for protocol in ("per-offset", "held-out"):
        committed = json.loads((folder / f"table1_{protocol}.json").read_text())
        assert set(tables[protocol]["methods"]) == set(committed["methods"])
        for name, entry in committed["methods"].items():
            mine = tables[protocol]["methods"][name]
            for key in ("success_rate", "success_by_offset", "chosen_settings",
                        "settings_succeeding_by_offset", "episodes"):
                assert mine[key] == entry[key], (protocol, name, key)
