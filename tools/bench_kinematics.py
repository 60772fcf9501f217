#!/usr/bin/env python3
"""Benchmark hapticbridge.kinematics: scalar per-call medians and batch throughput.

Compares, in the same run:
- the plain-float fast paths and the public array API of hapticbridge;
- a straightforward numpy-on-3-vectors implementation of the same formulas
  (the baseline a first attempt would write);
- roboticstoolbox-python, when installed, with the same arm in ETS and
  DHRobot form (the arm's absolute elbow θ3 becomes rtb's relative joint
  θ3 − θ2 − 90°; results are checked equal before timing).

Prints one JSON object on stdout (``--json-only`` for just that) and a human
summary on stderr. Figures are medians over repeated blocks; ratios are
against numbers measured in this same run. Targets: scalar
fk+jacobian ≤ 1.5 µs, batch fk ≥ 10 M configurations/s, ≥ 10× faster per
call than roboticstoolbox's fastest form.

    python tools/bench_kinematics.py --quick          # a few seconds
    python tools/bench_kinematics.py --seconds 0.5    # per measurement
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
from hapticbridge.model import OMNI
from hapticbridge.stylus import stylus_pose_fast  # the full pose's cost (tools/bench_stylus.py has more)

TARGET_FK_JAC_US = 1.5
TARGET_BATCH_FK_MPS = 10.0
TARGET_RTB_RATIO = 10.0


def batch_rate(fn, arg, seconds: float, min_reps: int = 3) -> dict:
    """``benchutil.batch_rate`` of ``fn(arg)`` on a batch of len(arg) configurations."""
    return _batch_rate(lambda: fn(arg), len(arg), seconds, min_reps, rate_key="mconf_per_s")


# -------------------------------------------------------------- baselines
def numpy3_fk_jac_tau(q, F, l1=OMNI.l1, l2=OMNI.l2, l3=OMNI.l3):
    """The same formulas written with numpy on 3-vectors (the naive baseline)."""
    s = np.sin(q)
    c = np.cos(q)
    r = l2 * c[1] + l3 * s[2]
    p = np.array([c[0] * r, s[0] * r, l1 + l2 * s[1] - l3 * c[2]])
    J = np.array([[-r * s[0], -l2 * c[0] * s[1], l3 * c[0] * c[2]],
                  [r * c[0], -l2 * s[0] * s[1], l3 * s[0] * c[2]],
                  [0.0, l2 * c[1], l3 * s[2]]])
    return p, J, J.T @ F


def numpy_loop_fk(Q, l1=OMNI.l1, l2=OMNI.l2, l3=OMNI.l3):
    """Batch FK as a Python loop of math calls (the batch baseline)."""
    out = np.empty_like(Q)
    fk = kin.fk_fast
    for i, (a, b, c) in enumerate(Q.tolist()):
        out[i] = fk(a, b, c)
    return out


def rtb_models():
    """The OMNI arm in roboticstoolbox's ETS and DHRobot forms, or None if not installed."""
    try:
        import roboticstoolbox as rtb
        from roboticstoolbox import ET
    except Exception as e:  # not installed, or broken
        return None, f"{type(e).__name__}: {e}"
    m = OMNI
    ets = ET.tz(m.l1) * ET.Rz() * ET.Rx(math.pi / 2) * ET.Rz() * ET.tx(m.l2) * ET.Rz() * ET.tx(m.l3)
    dh = rtb.DHRobot([rtb.RevoluteDH(d=m.l1, alpha=math.pi / 2), rtb.RevoluteDH(a=m.l2),
                      rtb.RevoluteDH(a=m.l3)], name="OMNI")
    return {"rtb": rtb, "ets": ets, "dh": dh, "version": rtb.__version__}, None


def to_rtb(q):
    """Absolute-elbow angles → rtb's serial-chain angles (relative elbow)."""
    q = np.asarray(q, dtype=float)
    out = q.copy()
    out[..., 2] = q[..., 2] - q[..., 1] - math.pi / 2
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=0.3, help="time budget per measurement (s)")
    ap.add_argument("--quick", action="store_true", help="short run: 0.05 s a measurement, smaller batches")
    ap.add_argument("--sizes", type=str, default="100000,1000000", help="batch sizes, comma-separated")
    ap.add_argument("--rtb-batch", type=int, default=10000, help="batch size for roboticstoolbox")
    ap.add_argument("--no-rtb", action="store_true", help="skip roboticstoolbox even if installed")
    ap.add_argument("--json-only", action="store_true", help="print only the JSON")
    args = ap.parse_args(argv)
    sec = 0.05 if args.quick else args.seconds
    sizes = [int(float(s)) for s in args.sizes.split(",") if s.strip()]
    if args.quick:
        sizes = [min(s, 100000) for s in sizes]
    rng = np.random.default_rng(0)

    q = (0.1, 0.3, 0.5)
    F = (0.5, -0.3, 1.0)
    p = kin.fk_fast(*q)
    qa, Fa, pa = np.array(q), np.array(F), np.array(p)
    jt = kin.jacobian_transpose_times

    def tick_fast():
        fj = kin.fk_jacobian_fast(0.1, 0.3, 0.5, OMNI)
        return jt(fj[3:], 0.5, -0.3, 1.0)

    scalar = {
        "fk_fast": per_call_us(lambda: kin.fk_fast(0.1, 0.3, 0.5, OMNI), sec),
        "jacobian_fast": per_call_us(lambda: kin.jacobian_fast(0.1, 0.3, 0.5, OMNI), sec),
        "fk_jacobian_fast": per_call_us(lambda: kin.fk_jacobian_fast(0.1, 0.3, 0.5, OMNI), sec),
        "fk_jacobian_jtF_fast": per_call_us(tick_fast, sec),
        "ik_fast": per_call_us(lambda: kin.ik_fast(p[0], p[1], p[2], OMNI), sec),
        "fk (array API, (3,))": per_call_us(lambda: kin.fk(qa), sec),
        "jacobian (array API, (3,))": per_call_us(lambda: kin.jacobian(qa), sec),
        "ik (array API, (3,))": per_call_us(lambda: kin.ik(pa), sec),
        "baseline numpy-3vec fk+J+JtF": per_call_us(lambda: numpy3_fk_jac_tau(qa, Fa), sec),
        "stylus_pose_fast (6-DOF pose)": per_call_us(
            lambda: stylus_pose_fast(0.1, 0.3, 0.5, 6.0, 0.4, 0.2, OMNI), sec),
    }

    batch = {}
    for n in sizes:
        Q = np.column_stack([rng.uniform(*OMNI.waist_range, n), rng.uniform(*OMNI.shoulder_range, n),
                             rng.uniform(0.0, 2.0, n)])
        P = kin.fk(Q)
        batch[f"fk n={n}"] = batch_rate(kin.fk, Q, sec)
        batch[f"jacobian n={n}"] = batch_rate(kin.jacobian, Q, sec)
        batch[f"ik n={n}"] = batch_rate(kin.ik, P, sec)
        QD = rng.uniform(-1.0, 1.0, (n, 3))
        batch[f"tip_velocity n={n}"] = batch_rate(lambda a: kin.tip_velocity(a, QD), Q, sec)
        QG = np.column_stack([Q, rng.uniform(*OMNI.gimbal_yaw_range, n),
                              rng.uniform(*OMNI.gimbal_pitch_range, n), rng.uniform(*OMNI.gimbal_roll_range, n)])
        batch[f"stylus_pose n={n}"] = batch_rate(lambda a: kin.stylus_pose(a[:, :3], a[:, 3:]), QG, sec)
    nloop = min(sizes[0], 20000)
    Qloop = rng.uniform(0.0, 1.0, (nloop, 3))
    batch[f"baseline python loop of fk_fast n={nloop}"] = batch_rate(numpy_loop_fk, Qloop, sec)

    rtb_info = {"installed": False}
    models, why = (None, "skipped (--no-rtb)") if args.no_rtb else rtb_models()
    if models is None:
        rtb_info["reason"] = why
    else:
        ets, dh = models["ets"], models["dh"]
        qr = to_rtb(qa)
        # same arm: positions and (converted) Jacobians agree
        J_rtb = ets.jacob0(qr)[:3]
        J_abs = J_rtb.copy()
        J_abs[:, 1] = J_rtb[:, 1] - J_rtb[:, 2]
        check = {"fk_max_abs_diff_m": float(np.abs(ets.eval(qr)[:3, 3] - pa).max()),
                 "dh_fk_max_abs_diff_m": float(np.abs(dh.fkine(qr).t - pa).max()),
                 "jacobian_max_abs_diff": float(np.abs(J_abs - kin.jacobian(qa)).max())}
        Tep = ets.eval(qr)
        q0_rtb = to_rtb(np.array([0.0, 0.6, 0.9]))  # a start near the workspace centre, not the answer; tol to reach ~1e-11 m like ours
        mask = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        sol = ets.ik_LM(Tep, q0=q0_rtb, mask=mask, tol=1e-20)
        check["ik_LM_success"] = bool(sol.success)
        check["ik_LM_position_error_m"] = float(np.abs(ets.eval(sol.q)[:3, 3] - pa).max())
        fast_calls = {
            "ets.eval (fk)": per_call_us(lambda: ets.eval(qr), sec),
            "ets.jacob0": per_call_us(lambda: ets.jacob0(qr), sec),
            "ets fk+J+JtF": per_call_us(lambda: (ets.eval(qr), ets.jacob0(qr)[:3].T @ Fa), sec),
            "ets.fkine (SE3)": per_call_us(lambda: ets.fkine(qr), sec),
            "ets.ik_LM (position)": per_call_us(lambda: ets.ik_LM(Tep, q0=q0_rtb, mask=mask, tol=1e-20), sec, block=20),
            "DHRobot.fkine": per_call_us(lambda: dh.fkine(qr), sec, block=50),
            "DHRobot.jacob0": per_call_us(lambda: dh.jacob0(qr), sec, block=20),
        }
        nr = args.rtb_batch
        Qr = to_rtb(rng.uniform(0.0, 1.0, (nr, 3)))
        rtb_batch = {f"ets.fkine batch n={nr}": batch_rate(ets.fkine, Qr, sec, min_reps=2)}
        rtb_info = {"installed": True, "version": models["version"], "same_arm_check": check,
                    "per_call": fast_calls, "batch": rtb_batch}

    med = {k: v["median_us"] for k, v in scalar.items()}
    ratios = {
        "numpy-3vec baseline / fk_jacobian_jtF_fast":
            med["baseline numpy-3vec fk+J+JtF"] / med["fk_jacobian_jtF_fast"],
        "python-loop batch / numpy batch fk (per configuration)":
            batch[f"fk n={sizes[0]}"]["mconf_per_s"] / batch[f"baseline python loop of fk_fast n={nloop}"]["mconf_per_s"],
    }
    if rtb_info["installed"]:
        rm = {k: v["median_us"] for k, v in rtb_info["per_call"].items()}
        ratios["rtb ets.eval / fk_fast"] = rm["ets.eval (fk)"] / med["fk_fast"]
        ratios["rtb ets.jacob0 / jacobian_fast"] = rm["ets.jacob0"] / med["jacobian_fast"]
        ratios["rtb ets fk+J+JtF / fk_jacobian_jtF_fast"] = rm["ets fk+J+JtF"] / med["fk_jacobian_jtF_fast"]
        ratios["rtb ets.ik_LM / ik_fast"] = rm["ets.ik_LM (position)"] / med["ik_fast"]
        ratios["rtb DHRobot.fkine / fk_fast"] = rm["DHRobot.fkine"] / med["fk_fast"]
        ratios["rtb DHRobot.jacob0 / jacobian_fast"] = rm["DHRobot.jacob0"] / med["jacobian_fast"]
        rb = next(iter(rtb_info["batch"].values()))
        ratios["batch fk: ours / rtb ets.fkine (configurations/s)"] = (
            batch[f"fk n={sizes[0]}"]["mconf_per_s"] / rb["mconf_per_s"])
    big = max(sizes)
    targets = {
        "fk_jacobian_fast <= 1.5 us": med["fk_jacobian_fast"] <= TARGET_FK_JAC_US,
        f"batch fk n={big} >= 10 M/s": batch[f"fk n={big}"]["mconf_per_s"] >= TARGET_BATCH_FK_MPS,
        "stylus_pose_fast <= 3 us": med["stylus_pose_fast (6-DOF pose)"] <= 3.0,
        f"batch stylus_pose n={big} >= 2 M/s": batch[f"stylus_pose n={big}"]["mconf_per_s"] >= 2.0,
    }
    if rtb_info["installed"]:
        targets[">= 10x faster per call than rtb's fastest form (fk)"] = (
            min(rtb_info["per_call"]["ets.eval (fk)"]["median_us"],
                rtb_info["per_call"]["DHRobot.fkine"]["median_us"]) / med["fk_fast"] >= TARGET_RTB_RATIO)
        targets[">= 10x faster per call than rtb's fastest form (fk+J+JtF)"] = (
            rtb_info["per_call"]["ets fk+J+JtF"]["median_us"] / med["fk_jacobian_jtF_fast"] >= TARGET_RTB_RATIO)

    result = {
        "benchmark": "kinematics",
        "python": platform.python_version(), "numpy": np.__version__,
        "machine": platform.machine(), "seconds_per_measurement": sec,
        "scalar_per_call": scalar, "batch": batch, "roboticstoolbox": rtb_info,
        "ratios": ratios, "targets_met": targets,
    }
    print(json.dumps(result, indent=None if args.json_only else 1))
    if not args.json_only:
        heading = (f"roboticstoolbox {rtb_info['version']} (same arm; max |Δp| "
                   f"{rtb_info['same_arm_check']['fk_max_abs_diff_m']:.1e} m)") if rtb_info["installed"] else ""
        write_summary("hapticbridge kinematics benchmark", scalar, batch, "mconf_per_s", "configurations",
                      rtb_info, heading, ratios, targets)
    return 0


if __name__ == "__main__":
    sys.exit(main())
