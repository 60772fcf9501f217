"""Export a recording to CSV or NPZ, and offline RTS smoothing of the joints.

CSV columns (one row per servo tick; SI units, base frame), in this order:

    t_s                      device time (s)
    tick, seq                servo tick, transport sequence number
    raw1..raw3               raw joint readings (transport units: counts or vendor rad)
    raw_gimbal1..3           raw gimbal readings (transport units)
    q1_rad..q3_rad           filtered joint angles θ1..θ3 (rad)
    qd1_rad_s..qd3_rad_s     filtered joint velocities (rad/s)
    x_m, y_m, z_m            tip position (m)
    vx_m_s, vy_m_s, vz_m_s   tip velocity (m/s)
    yaw_rad, pitch_rad, roll_rad   gimbal angles (rad)
    qx, qy, qz, qw           stylus orientation quaternion
    buttons                  button bitmask
    fx_N, fy_N, fz_N         commanded tip force after safety (N)
    tau1_Nm..tau3_Nm         joint torques sent (N·m)
    fault_code, mode_code, status
    host_t_s                 host monotonic clock when the tick was recorded (s; its differences
                             are the real servo periods)
    log_time_ns              MCAP log time (ns since the Unix epoch)
    [q1s_rad..q3s_rad, qd1s_rad_s..qd3s_rad_s]   with smoothing: RTS-smoothed angles, velocities

Floats are written in Python's shortest round-trip form, so ``read_csv``
gives back the same numbers bit for bit. NPZ holds the same columns under the same names.
"""
from __future__ import annotations

import os
from typing import Optional, Union

import numpy as np

from .layout import FIELDS
from .reader import Recording

__all__ = ["EXPORT_COLUMNS", "columns", "to_csv", "to_npz", "read_csv", "rts_smooth"]

_NAMES = {
    "t": ["t_s"], "tick": ["tick"], "seq": ["seq"],
    "raw": ["raw1", "raw2", "raw3"], "raw_gimbal": ["raw_gimbal1", "raw_gimbal2", "raw_gimbal3"],
    "q": ["q1_rad", "q2_rad", "q3_rad"], "qd": ["qd1_rad_s", "qd2_rad_s", "qd3_rad_s"],
    "position": ["x_m", "y_m", "z_m"], "velocity": ["vx_m_s", "vy_m_s", "vz_m_s"],
    "gimbal": ["yaw_rad", "pitch_rad", "roll_rad"], "orientation": ["qx", "qy", "qz", "qw"],
    "buttons": ["buttons"], "force": ["fx_N", "fy_N", "fz_N"], "torque": ["tau1_Nm", "tau2_Nm", "tau3_Nm"],
    "fault_code": ["fault_code"], "mode_code": ["mode_code"], "status": ["status"],
    "host_t": ["host_t_s"],
}
assert list(_NAMES) == [f.name for f in FIELDS]
#: (column, source field, index or None) in CSV order (without the smoothed columns)
EXPORT_COLUMNS: list[tuple[str, str, Optional[int]]] = [
    (name, f.name, i if f.n > 1 else None) for f in FIELDS for i, name in enumerate(_NAMES[f.name])
] + [("log_time_ns", "log_time", None)]
_SMOOTH_COLUMNS = ["q1s_rad", "q2s_rad", "q3s_rad", "qd1s_rad_s", "qd2s_rad_s", "qd3s_rad_s"]
_INT_FIELDS = {f.name for f in FIELDS if f.kind != "f8"} | {"log_time"}


def rts_smooth(t: np.ndarray, q: np.ndarray, *, noise_rad: float = 2e-4,
               accel_rad_s2: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Offline smoothing of joint angles: filterpy's KalmanFilter forward and
    its Rauch-Tung-Striebel smoother backward, per joint, constant-velocity
    model with white acceleration.

    ``t`` (N,) s; ``q`` (N, 3) rad, taken as measurements with standard
    deviation ``noise_rad``; ``accel_rad_s2`` the acceleration noise density.
    Returns smoothed angles (N, 3) rad and velocities (N, 3) rad/s.
    """
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 3 or len(t) != len(q):
        raise ValueError(f"rts_smooth takes t (N,) and q (N, 3), got {t.shape} and {q.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise ValueError("rts_smooth: t and q must be finite")
    if not (noise_rad > 0 and accel_rad_s2 > 0):
        raise ValueError("rts_smooth: noise_rad and accel_rad_s2 must be positive")
    n = len(t)
    qs, qds = np.empty_like(q), np.empty_like(q)
    if n < 3:
        qs[:] = q
        qds[:] = 0.0
        return qs, qds
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ValueError("rts_smooth: device time must increase")
    for j in range(3):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.F = np.array([[1.0, dt], [0.0, 1.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[noise_rad ** 2]])
        kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_rad_s2 ** 2)
        kf.x = np.array([[q[0, j]], [0.0]])
        kf.P = np.diag([noise_rad ** 2, 1.0])
        means, covs, _, _ = kf.batch_filter(q[:, j])
        xs, _, _, _ = kf.rts_smoother(means, covs)
        qs[:, j] = xs[:, 0, 0]
        qds[:, j] = xs[:, 1, 0]
    return qs, qds


def columns(rec: Recording, *, smooth: bool = False, **smooth_options) -> dict:
    """Column name → 1-D array, in EXPORT_COLUMNS order (+ smoothed columns)."""
    out = {}
    for name, fld, i in EXPORT_COLUMNS:
        arr = getattr(rec, fld)
        out[name] = arr if i is None else arr[:, i]
    if smooth:
        qs, qds = rts_smooth(rec.t, rec.q, **smooth_options)
        for k in range(3):
            out[_SMOOTH_COLUMNS[k]] = qs[:, k]
            out[_SMOOTH_COLUMNS[3 + k]] = qds[:, k]
    return out


def to_csv(rec: Recording, path: Union[str, os.PathLike], *, smooth: bool = False, **smooth_options) -> int:
    """Write ``rec`` as CSV (header line of column names, see the module doc); rows written."""
    cols = columns(rec, smooth=smooth, **smooth_options)
    ints = _int_columns()
    text = [list(map(str, v.astype(np.int64).tolist())) if n in ints else list(map(repr, v.astype(float).tolist()))
            for n, v in cols.items()]
    with open(path, "w", newline="") as f:
        f.write(",".join(cols) + "\n")
        for row in zip(*text):
            f.write(",".join(row))
            f.write("\n")
    return len(rec)


def _int_columns() -> set:
    return {name for name, fld, _ in EXPORT_COLUMNS if fld in _INT_FIELDS}


def to_npz(rec: Recording, path: Union[str, os.PathLike], *, smooth: bool = False, **smooth_options) -> int:
    """Write ``rec`` as a compressed NPZ with one array per column; rows written."""
    cols = columns(rec, smooth=smooth, **smooth_options)
    np.savez_compressed(path, **cols)
    return len(rec)


def read_csv(path: Union[str, os.PathLike]) -> dict:
    """Read a CSV written by ``to_csv`` back into column name → array (ints exact)."""
    with open(path) as f:
        header = f.readline().strip().split(",")
    ints = _int_columns()
    dtype = [(n, np.int64 if n in ints else np.float64) for n in header]
    data = np.loadtxt(path, delimiter=",", skiprows=1, dtype=dtype, ndmin=1)
    return {n: np.asarray(data[n]) for n in header}
