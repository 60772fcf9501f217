"""Rotations and random poses shared by the stylus, quaternion and gimbal-fit tests."""
from __future__ import annotations

import math

import numpy as np

from hapticbridge.model import OMNI


def rot_axis(axis, angle):
    """The rotation by ``angle`` (rad) about ``axis`` (Rodrigues), (3, 3)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def rng_poses(n, seed=0, model=OMNI):
    """Random joint and gimbal angles inside the model's ranges: (n, 3) and (n, 3)."""
    rng = np.random.default_rng(seed)
    q1 = rng.uniform(*model.waist_range, n)
    q2 = rng.uniform(*model.shoulder_range, n)
    q3 = q2 + rng.uniform(*model.elbow_rel_range, n)
    g = np.stack([rng.uniform(*model.gimbal_yaw_range, n), rng.uniform(*model.gimbal_pitch_range, n),
                  rng.uniform(*model.gimbal_roll_range, n)], axis=1)
    return np.stack([q1, q2, q3], axis=1), g
