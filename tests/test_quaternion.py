"""Quaternions and rotation matrices (hapticbridge.quaternion): conversions, algebra, checks."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hapticbridge import quaternion as qt
from pose_helpers import rot_axis


def _half_turns():
    axes = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, -1, 1), (1, -2, 3)]
    return [rot_axis(a, math.pi) for a in axes] + [rot_axis(a, math.pi - 1e-9) for a in axes]


def test_quaternion_matrix_round_trip_every_branch():
    rng = np.random.default_rng(4)
    qs = rng.normal(size=(2000, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    R = qt.matrix_from_quat(qs)
    R = np.concatenate([R, np.array(_half_turns()), np.eye(3)[None]])
    q_back = qt.quat_from_matrix(R)
    np.testing.assert_allclose(qt.matrix_from_quat(q_back), R, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q_back, axis=1), 1.0, atol=1e-12)
    assert (q_back[:, 3] >= 0.0).all()
    canon = qs * np.where(qs[:, 3:4] < 0, -1.0, 1.0)
    np.testing.assert_allclose(q_back[:2000], canon, atol=1e-12)
    # the scalar form takes the same branches and gives the same numbers
    for Rk, qk in zip(R, q_back):
        np.testing.assert_allclose(qt.quat_from_matrix(Rk), qk, atol=1e-15)


def test_quaternion_known_values_w_last():
    np.testing.assert_allclose(qt.quat_from_matrix(np.eye(3)), [0, 0, 0, 1])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(qt.quat_from_matrix(rot_axis((0, 0, 1), math.pi / 2)), [0, 0, s, s],
                               atol=1e-15)
    np.testing.assert_allclose(qt.matrix_from_quat([s, 0, 0, s]), rot_axis((1, 0, 0), math.pi / 2),
                               atol=1e-15)
    # not normalised: normalised first
    np.testing.assert_allclose(qt.matrix_from_quat([0, 0, 2, 2]), rot_axis((0, 0, 1), math.pi / 2),
                               atol=1e-15)


def test_quaternion_functions_reject_bad_input():
    with pytest.raises(ValueError, match="zero"):
        qt.matrix_from_quat([0, 0, 0, 0])
    with pytest.raises(ValueError, match="NaN"):
        qt.matrix_from_quat([0, 0, float("nan"), 1])
    with pytest.raises(ValueError, match="shape"):
        qt.matrix_from_quat([0, 0, 1])
    with pytest.raises(ValueError, match="proper rotation"):
        qt.quat_from_matrix(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(ValueError, match="proper rotation"):
        qt.quat_from_matrix(2.0 * np.eye(3))
    with pytest.raises(ValueError, match="matrix 1"):
        qt.quat_from_matrix(np.stack([np.eye(3), 2.0 * np.eye(3)]))
    with pytest.raises(ValueError, match="shape"):
        qt.quat_from_matrix(np.eye(4))
    with pytest.raises(ValueError, match="inf"):
        qt.quat_from_matrix(np.full((3, 3), np.inf))


def test_quaternion_algebra_matches_matrices():
    rng = np.random.default_rng(21)
    a, b = rng.normal(size=(2, 500, 4))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    Ra, Rb = qt.matrix_from_quat(a), qt.matrix_from_quat(b)
    np.testing.assert_allclose(qt.matrix_from_quat(qt.quat_multiply(a, b)), Ra @ Rb, atol=1e-12)
    np.testing.assert_allclose(qt.matrix_from_quat(qt.quat_conjugate(a)), np.transpose(Ra, (0, 2, 1)),
                               atol=1e-12)
    rel = np.einsum("nji,njk->nik", Ra, Rb)
    expected = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(qt.quat_angle(a, b), expected, atol=1e-6)
    assert qt.quat_angle(a[0], -a[0]) == pytest.approx(0.0, abs=1e-7)  # q and −q: one rotation
    s = math.sqrt(0.5)
    assert qt.quat_angle([0, 0, 0, 1], [0, 0, s, s]) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match="zero"):
        qt.quat_angle([0, 0, 0, 0], [0, 0, 0, 1])


def test_quat_make_continuous_removes_hemisphere_jumps():
    # the stylus rolled through a half turn: canonical w ≥ 0 quaternions jump sign at w = 0
    roll = np.linspace(0.0, 2.0 * math.pi, 200)
    q = np.stack([np.sin(roll / 2), np.zeros_like(roll), np.zeros_like(roll), np.cos(roll / 2)], axis=1)
    canon = qt.quat_from_matrix(qt.matrix_from_quat(q))
    assert (np.sum(canon[1:] * canon[:-1], axis=1) < 0).any()
    cont = qt.quat_make_continuous(canon)
    assert (np.sum(cont[1:] * cont[:-1], axis=1) > 0).all()
    np.testing.assert_allclose(qt.matrix_from_quat(cont), qt.matrix_from_quat(canon), atol=1e-12)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        qt.quat_make_continuous([0, 0, 0, 1])
