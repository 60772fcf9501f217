"""Identifying a unit's gimbal map (hapticbridge.calibration.gimbal_fit) from measured orientations."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hapticbridge import frames
from hapticbridge import stylus as sty
from hapticbridge.calibration import fit_gimbal_map
from hapticbridge.model import OMNI
from pose_helpers import rng_poses, rot_axis


def _small_rotations(n, sigma, rng):
    out = []
    for v in rng.normal(scale=sigma, size=(n, 3)):
        out.append(rot_axis(v, float(np.linalg.norm(v))) if np.linalg.norm(v) > 0 else np.eye(3))
    return np.array(out)


@pytest.mark.parametrize("signs, offsets", [((1.0, 1.0, 1.0), (2 * math.pi, 0.0, 0.0)),
                                            ((-1.0, -1.0, 1.0), (math.pi, -0.75 * math.pi, 0.0)),
                                            ((1.0, -1.0, -1.0), (0.4, 0.3, 0.0))])
def test_fit_gimbal_map_recovers_a_units_map_from_noisy_vendor_orientations(signs, offsets):
    rng = np.random.default_rng(12)
    Q, G_true = rng_poses(60, seed=13)
    s, o = np.array(signs), np.array(offsets)
    g_vendor = frames._wrap((G_true - o) / s) + rng.normal(scale=OMNI.gimbal_rad_per_count, size=G_true.shape)
    C = rot_axis((0.3, -1.0, 0.5), 2.0)  # the vendor's stylus body axes: unknown to the fit
    measured = sty.stylus_pose(Q, G_true).rotation @ C @ _small_rotations(60, math.radians(0.2), rng)
    fit = fit_gimbal_map(Q, g_vendor, measured)
    assert fit.signs == signs
    np.testing.assert_allclose(frames._wrap(np.array(fit.offsets) - o), 0.0, atol=0.01)
    np.testing.assert_allclose(fit.body_rotation, C, atol=0.01)
    assert fit.rms_error_rad < math.radians(0.5) and fit.in_range == 1.0
    # the fitted map, used as a calibration, reproduces the measured orientations
    m = OMNI.with_(gimbal_signs=fit.signs, gimbal_offsets=fit.offsets)
    R = sty.stylus_pose(Q, np.stack(frames.vendor_gimbal_to_model(*g_vendor.T, m), axis=1), m).rotation
    err = np.arccos(np.clip((np.einsum("nij,nij->n", R @ fit.body_rotation, measured) - 1) / 2, -1, 1))
    assert err.max() < math.radians(1.0)


def test_fit_gimbal_map_rejects_bad_input():
    Q, G = rng_poses(10, seed=1)
    R = sty.stylus_pose(Q, G).rotation
    with pytest.raises(ValueError, match="at least 6"):
        fit_gimbal_map(Q[:5], G[:5], R[:5])
    with pytest.raises(ValueError, match="shapes"):
        fit_gimbal_map(Q, G[:9], R)
    with pytest.raises(ValueError, match="proper rotation"):
        fit_gimbal_map(Q, G, R * 2.0)
    bad = R.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_gimbal_map(Q, G, bad)
