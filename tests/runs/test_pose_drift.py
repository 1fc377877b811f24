"""benchmarks/pose_drift.py: the camera optimizer's per-camera correction in degrees, pixels and centimetres."""

import numpy as np
import pytest
from benchmark_scripts import load_benchmark

drift = load_benchmark("pose_drift")


def test_drift_summary_hand_computed():
    """Two cameras rotated 0.01 rad in opposite senses about x, one also moved (0.03, 0.04, 0) units at 2 m per unit:
    0.573 deg and 1.25 px each at f = 125 px, 10 cm and 0 cm; nothing in common, so the residual is the whole angle."""
    adj = np.array([[0.03, 0.04, 0.0, 0.01, 0.0, 0.0],
                    [0.0, 0.0, 0.0, -0.01, 0.0, 0.0]])
    s = drift.drift_summary(adj, focal_px=125.0, metres_per_unit=2.0)
    np.testing.assert_allclose(s["rotation_deg"], [0.5729578, 0.5729578], rtol=1e-6)
    np.testing.assert_allclose(s["rotation_px"], [1.25, 1.25])
    np.testing.assert_allclose(s["translation_cm"], [10.0, 0.0])
    assert s["common_rotation_deg"] == pytest.approx(0.0)
    np.testing.assert_allclose(s["residual_rotation_deg"], s["rotation_deg"])


def test_a_drift_of_the_whole_rig_is_common_not_residual():
    adj = np.tile([0.0, 0.0, 0.0, 0.0, 0.006, 0.008], (5, 1))  # every camera the same 0.01 rad
    s = drift.drift_summary(adj, focal_px=100.0, metres_per_unit=1.0)
    assert s["common_rotation_deg"] == pytest.approx(np.degrees(0.01))
    np.testing.assert_allclose(s["residual_rotation_deg"], 0.0, atol=1e-12)


def test_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="N x 6"):
        drift.drift_summary(np.zeros((3, 7)), 100.0, 1.0)
