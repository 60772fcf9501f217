"""Calibration: a transport's raw units ↔ model joint angles, gimbal angles and torques.

- ``maps``: the affine per-joint maps (``Calibration``) and each unit's defaults;
- ``files``: reading and validating JSON/TOML calibration files;
- ``gimbal_fit``: identifying a unit's gimbal map from measured stylus orientations.

Everything is importable from ``hapticbridge.calibration`` itself.
"""
from __future__ import annotations

from ..errors import CalibrationError
from .files import MAX_DEPTH, MAX_FILE_BYTES, load_calibration_file
from .gimbal_fit import GimbalFit, fit_gimbal_map
from .maps import GIMBAL_UNITS, JOINT_UNITS, TORQUE_UNITS, Calibration, default_gimbal_count_map

__all__ = ["Calibration", "CalibrationError", "load_calibration_file",
           "default_gimbal_count_map", "JOINT_UNITS", "GIMBAL_UNITS", "TORQUE_UNITS",
           "MAX_FILE_BYTES", "MAX_DEPTH", "GimbalFit", "fit_gimbal_map"]
