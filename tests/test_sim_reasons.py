"""Failure reasons of insertion episodes (pure classification, no physics)."""

import numpy as np

from tpsn_jax.sim import insertion


def test_classify_reports_the_first_failed_check_in_order():
    ok = dict(finite=True, peak_speed=1.0, grasped=True, depth=0.05, lateral=0.0, angle=0.0)
    cases = [({}, 0), (dict(finite=False, depth=-1.0), 1), (dict(peak_speed=np.inf), 2),
             (dict(peak_speed=1e4, grasped=False), 2), (dict(grasped=False), 3),
             (dict(depth=0.0), 4), (dict(depth=np.nan), 4), (dict(lateral=0.1), 5),
             (dict(angle=np.radians(30.0)), 6), (dict(lateral=0.1, angle=1.0), 5)]
    for change, code in cases:
        args = {k: np.asarray(v) for k, v in {**ok, **change}.items()}
        reason = insertion.classify(**args)
        assert int(reason) == code, (change, int(reason))
        assert insertion.failure_reason(insertion.Outcome(
            *[None] * 8, reason=reason, peak_speed=None)) == insertion.REASONS[code]


def test_classify_is_elementwise_over_a_batch():
    b = dict(finite=np.array([True, False, True]), peak_speed=np.array([1.0, 1.0, 1.0]),
             grasped=np.array([True, True, False]), depth=np.array([0.05, 0.05, 0.05]),
             lateral=np.zeros(3), angle=np.zeros(3))
    reason = insertion.classify(**b)
    np.testing.assert_array_equal(reason, [0, 1, 3])
