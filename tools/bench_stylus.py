#!/usr/bin/env python3
"""Benchmark hapticbridge.stylus: the full 6-DOF stylus pose, scalar and batch.

Compares, in the same run:
- the plain-float fast paths (``stylus_pose_fast``, ``stylus_quaternion_fast``)
  and the array API (``stylus_pose`` on (3,) and on (N, 3));
- the arm's position-only ``kinematics.fk_fast`` (what the full pose costs on top);
- a straightforward numpy implementation of the same chain (3×3 matrix
  products, then a quaternion): the baseline a first attempt would write;
- a Python loop of the fast path (the batch baseline);
- scipy's ``Rotation.from_matrix(...).as_quat()`` for batch quaternions;
- roboticstoolbox-python, when installed: the same six-joint chain as an ETS
  (checked equal before timing; ``ets.eval`` gives a 4×4 only, no quaternion).

Prints one JSON object on stdout (``--json-only`` for just that) and a human
summary on stderr. Figures are medians over repeated blocks; ratios are
against numbers measured in this same run. Targets: scalar
``stylus_pose_fast`` ≤ 3 µs, batch ``stylus_pose`` ≥ 2 M poses/s.

    python tools/bench_stylus.py --quick          # a few seconds
    python tools/bench_stylus.py --seconds 0.5    # per measurement
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys

import numpy as np
from benchutil import batch_rate as _batch_rate
from benchutil import per_call_us, write_summary

from hapticbridge import kinematics as kin
from hapticbridge import stylus as sty
from hapticbridge.model import OMNI

TARGET_SCALAR_US = 3.0
TARGET_BATCH_MPS = 2.0


def batch_rate(fn, n: int, seconds: float, min_reps: int = 3) -> dict:
    """``benchutil.batch_rate`` of ``fn()`` on a batch of ``n`` poses."""
    return _batch_rate(fn, n, seconds, min_reps, rate_key="mposes_per_s")


# -------------------------------------------------------------- baselines
def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_E = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_RX90 = _rx(math.pi / 2)


def numpy_pose(q, g, m=OMNI):
    """The same chain with numpy 3×3 products and a numpy quaternion (the naive baseline)."""
    R = _rz(q[0]) @ _RX90 @ _rz(q[2] - math.pi / 2) @ _rx(g[0]) @ _rz(g[1] + m.gimbal_pitch_tilt) \
        @ _rx(-g[2]) @ _E
    r = m.l2 * math.cos(q[1]) + m.l3 * math.sin(q[2])
    p = np.array([math.cos(q[0]) * r, math.sin(q[0]) * r, m.l1 + m.l2 * math.sin(q[1]) - m.l3 * math.cos(q[2])])
    w = 0.5 * math.sqrt(max(1.0 + np.trace(R), 0.0))
    quat = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 0.0]) / (4.0 * w)
    quat[3] = w
    return p, quat, p + m.stylus_length * R[:, 2]


def python_loop(Q, G):
    fast = sty.stylus_pose_fast
    out = np.empty((len(Q), 10))
    for i, (a, b) in enumerate(zip(Q.tolist(), G.tolist())):
        out[i] = fast(a[0], a[1], a[2], b[0], b[1], b[2], OMNI)
    return out


def rtb_chain():
    """The six-joint chain as a roboticstoolbox ETS (relative elbow), or (None, reason)."""
    try:
        from roboticstoolbox import ET
        import roboticstoolbox as rtb
    except Exception as e:
        return None, f"{type(e).__name__}: {e}"
    m = OMNI
    ets = (ET.tz(m.l1) * ET.Rz() * ET.Rx(math.pi / 2) * ET.Rz() * ET.tx(m.l2) * ET.Rz() * ET.tx(m.l3)
           * ET.Rx() * ET.Rz(m.gimbal_pitch_tilt) * ET.Rz() * ET.Rx(flip=True)
           * ET.Rz(math.pi / 2) * ET.Rx(math.pi / 2))
    return {"ets": ets, "version": rtb.__version__}, None


def to_rtb(q, g):
    q = np.asarray(q, float)
    return np.array([q[0], q[1], q[2] - q[1] - math.pi / 2, g[0], g[1], g[2]])


def sample_poses(n, rng):
    m = OMNI
    q2 = rng.uniform(*m.shoulder_range, n)
    Q = np.column_stack([rng.uniform(*m.waist_range, n), q2, q2 + rng.uniform(*m.elbow_rel_range, n)])
    G = np.column_stack([rng.uniform(*m.gimbal_yaw_range, n), rng.uniform(*m.gimbal_pitch_range, n),
                         rng.uniform(*m.gimbal_roll_range, n)])
    return Q, G


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=0.3, help="time budget per measurement (s)")
    ap.add_argument("--quick", action="store_true", help="short run: 0.05 s a measurement, smaller batches")
    ap.add_argument("--sizes", type=str, default="100000,1000000", help="batch sizes, comma-separated")
    ap.add_argument("--no-rtb", action="store_true", help="skip roboticstoolbox even if installed")
    ap.add_argument("--json-only", action="store_true", help="print only the JSON")
    args = ap.parse_args(argv)
    sec = 0.05 if args.quick else args.seconds
    sizes = [int(float(s)) for s in args.sizes.split(",") if s.strip()]
    if args.quick:
        sizes = [min(s, 100000) for s in sizes]
    rng = np.random.default_rng(0)

    q, g = (0.1, 0.5, 0.3), (6.0, 0.4, 0.2)
    qa, ga = np.array(q), np.array(g)
    ref = sty.stylus_pose(qa, ga)
    base = numpy_pose(qa, ga)
    check = {"numpy_baseline_max_abs_diff": float(max(np.abs(base[0] - ref.position).max(),
                                                      np.abs(base[1] - ref.quaternion).max(),
                                                      np.abs(base[2] - ref.pen).max()))}

    scalar = {
        "stylus_pose_fast": per_call_us(lambda: sty.stylus_pose_fast(0.1, 0.5, 0.3, 6.0, 0.4, 0.2, OMNI), sec),
        "stylus_quaternion_fast": per_call_us(
            lambda: sty.stylus_quaternion_fast(0.1, 0.5, 0.3, 6.0, 0.4, 0.2, OMNI), sec),
        "stylus_rotation_fast": per_call_us(
            lambda: sty.stylus_rotation_fast(0.1, 0.5, 0.3, 6.0, 0.4, 0.2, OMNI), sec),
        "stylus_pose (array API, (3,))": per_call_us(lambda: sty.stylus_pose(qa, ga), sec),
        "reference kinematics.fk_fast (position only)": per_call_us(
            lambda: kin.fk_fast(0.1, 0.5, 0.3, OMNI), sec),
        "baseline numpy 3x3 chain + quaternion": per_call_us(lambda: numpy_pose(qa, ga), sec),
    }

    batch = {}
    for n in sizes:
        Q, G = sample_poses(n, rng)
        batch[f"stylus_pose n={n}"] = batch_rate(lambda: sty.stylus_pose(Q, G), n, sec)
        R = sty.stylus_pose(Q, G).rotation
        batch[f"quat_from_matrix n={n}"] = batch_rate(lambda: sty.quat_from_matrix(R), n, sec)
    nloop = min(sizes[0], 20000)
    Ql, Gl = sample_poses(nloop, rng)
    batch[f"baseline python loop of stylus_pose_fast n={nloop}"] = batch_rate(
        lambda: python_loop(Ql, Gl), nloop, sec)
    scipy_info = {"installed": False}
    try:
        from scipy.spatial.transform import Rotation
        Rs = sty.stylus_pose(*sample_poses(sizes[0], rng)).rotation
        diff = np.abs(np.abs(np.einsum("ni,ni->n", Rotation.from_matrix(Rs).as_quat(),
                                       sty.quat_from_matrix(Rs))) - 1.0).max()
        batch[f"baseline scipy Rotation.from_matrix().as_quat() n={sizes[0]}"] = batch_rate(
            lambda: Rotation.from_matrix(Rs).as_quat(), sizes[0], sec)
        import scipy
        scipy_info = {"installed": True, "version": scipy.__version__, "max_abs_dot_minus_1": float(diff)}
    except ImportError as e:
        scipy_info["reason"] = str(e)

    rtb_info = {"installed": False}
    models, why = (None, "skipped (--no-rtb)") if args.no_rtb else rtb_chain()
    if models is None:
        rtb_info["reason"] = why
    else:
        ets = models["ets"]
        qr = to_rtb(qa, ga)
        T = ets.eval(qr)
        same = {"position_max_abs_diff_m": float(np.abs(T[:3, 3] - ref.position).max()),
                "rotation_max_abs_diff": float(np.abs(T[:3, :3] - ref.rotation).max())}
        per_call = {"ets.eval (4x4)": per_call_us(lambda: ets.eval(qr), sec),
                    "ets.fkine (SE3)": per_call_us(lambda: ets.fkine(qr), sec, block=50)}
        nr = min(sizes[0], 10000)
        Qr, Gr = sample_poses(nr, rng)
        QR = np.column_stack([Qr[:, 0], Qr[:, 1], Qr[:, 2] - Qr[:, 1] - math.pi / 2, Gr])
        rtb_batch = {f"ets.fkine batch n={nr}": batch_rate(lambda: ets.fkine(QR), nr, sec, min_reps=2)}
        rtb_info = {"installed": True, "version": models["version"], "same_chain_check": same,
                    "per_call": per_call, "batch": rtb_batch}

    med = {k: v["median_us"] for k, v in scalar.items()}
    n0 = sizes[0]
    ratios = {
        "numpy baseline / stylus_pose_fast": med["baseline numpy 3x3 chain + quaternion"] / med["stylus_pose_fast"],
        "stylus_pose_fast / fk_fast (cost of the full pose over position only)":
            med["stylus_pose_fast"] / med["reference kinematics.fk_fast (position only)"],
        "batch stylus_pose / python loop (poses per second)":
            batch[f"stylus_pose n={n0}"]["mposes_per_s"]
            / batch[f"baseline python loop of stylus_pose_fast n={nloop}"]["mposes_per_s"],
    }
    scipy_key = f"baseline scipy Rotation.from_matrix().as_quat() n={n0}"
    if scipy_key in batch:
        ratios["batch quat_from_matrix / scipy (poses per second)"] = (
            batch[f"quat_from_matrix n={n0}"]["mposes_per_s"] / batch[scipy_key]["mposes_per_s"])
    if rtb_info["installed"]:
        ratios["rtb ets.eval / stylus_pose_fast"] = rtb_info["per_call"]["ets.eval (4x4)"]["median_us"] / med["stylus_pose_fast"]
        rb = next(iter(rtb_info["batch"].values()))
        ratios["batch stylus_pose / rtb ets.fkine (poses per second)"] = (
            batch[f"stylus_pose n={n0}"]["mposes_per_s"] / rb["mposes_per_s"])
    big = max(sizes)
    targets = {
        f"stylus_pose_fast <= {TARGET_SCALAR_US} us": med["stylus_pose_fast"] <= TARGET_SCALAR_US,
        f"batch stylus_pose n={big} >= {TARGET_BATCH_MPS} M/s":
            batch[f"stylus_pose n={big}"]["mposes_per_s"] >= TARGET_BATCH_MPS,
    }
    result = {
        "benchmark": "stylus",
        "python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
        "seconds_per_measurement": sec, "same_result_checks": check, "scalar_per_call": scalar,
        "batch": batch, "scipy": scipy_info, "roboticstoolbox": rtb_info, "ratios": ratios,
        "targets_met": targets,
    }
    print(json.dumps(result, indent=None if args.json_only else 1))
    if not args.json_only:
        heading = (f"roboticstoolbox {rtb_info['version']} (same chain; max |ΔR| "
                   f"{rtb_info['same_chain_check']['rotation_max_abs_diff']:.1e})") if rtb_info["installed"] else ""
        write_summary("hapticbridge stylus pose benchmark", scalar, batch, "mposes_per_s", "poses",
                      rtb_info, heading, ratios, targets)
    return 0


if __name__ == "__main__":
    sys.exit(main())
