"""``hapticbridge fk`` and ``hapticbridge ik``: the kinematics from the command line.

    hapticbridge fk 0 15 20 --deg           tip position of a pose (m, base frame)
    hapticbridge ik 180 -15 80 --mm --json  joint angles reaching a point
    hapticbridge ik 10 20 -30 --vendor      the same from an OpenHaptics position (mm)

Human-readable output by default, one JSON object with ``--json``. Exit code
0 on success, 1 for an unreachable target, 2 for bad input (NaN, inf).
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from .. import kinematics as kin
from ..errors import UnreachableError
from ..model import MODELS, DeviceModel

__all__ = ["register", "MODELS"]


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=sorted(MODELS), default="omni",
                   help="device model (default: omni, l1 = l2 = l3 = 0.135 m)")
    p.add_argument("--json", action="store_true", help="print one JSON object (SI units)")


def register(subparsers) -> None:
    """Add the ``fk`` and ``ik`` subcommands to the top-level parser's subparsers."""
    p = subparsers.add_parser(
        "fk", help="forward kinematics: joint angles → tip position",
        description="Tip position (base frame) for joint angles θ1 waist, θ2 shoulder, "
                    "θ3 absolute elbow (0 = forearm hanging straight down). Radians unless --deg.")
    for name in ("q1", "q2", "q3"):
        p.add_argument(name, type=float, help=f"{name} (rad, or deg with --deg)")
    p.add_argument("--deg", action="store_true", help="angles in degrees")
    p.add_argument("--vendor", action="store_true",
                   help="Q1 Q2 Q3 are OpenHaptics joint angles j0 j1 j2 (θ1 = −j0, θ2 = j1, θ3 = j2)")
    p.add_argument("--gimbal", nargs=3, type=float, metavar=("YAW", "PITCH", "ROLL"),
                   help="gimbal angles (rad, or deg with --deg; with --vendor the OpenHaptics "
                        "gimbal angles g0 g1 g2): also print the full stylus pose")
    _add_common(p)
    p.set_defaults(func=cmd_fk)

    p = subparsers.add_parser(
        "ik", help="inverse kinematics: tip position → joint angles",
        description="Joint angles (elbow-up unless --branch) that put the tip at X Y Z "
                    "in the base frame (z up, x toward the user, y to the user's right). "
                    "Metres unless --mm.")
    for name in ("x", "y", "z"):
        p.add_argument(name, type=float, help=f"{name} (m, or mm with --mm)")
    p.add_argument("--mm", action="store_true", help="coordinates in millimetres")
    p.add_argument("--vendor", action="store_true",
                   help="X Y Z is an OpenHaptics position (HD frame: x right, y up, z toward the user; mm)")
    p.add_argument("--branch", choices=kin.BRANCHES, default="elbow_up")
    p.add_argument("--clamp", action="store_true",
                   help="project an unreachable target onto the reachable set instead of failing")
    p.add_argument("--limits", action="store_true",
                   help="also fail (exit 1) when the solution lies outside the joint limits")
    _add_common(p)
    p.set_defaults(func=cmd_ik)


def _bad_input(values, what: str) -> int:
    print(f"error: {what} must be finite numbers, got {values}", file=sys.stderr)
    return 2


def _pose_report(q, model: DeviceModel) -> dict:
    p = kin.fk(q, model)
    return {
        "model": model.name,
        "q_rad": [float(v) for v in q],
        "q_deg": [math.degrees(v) for v in q],
        "position_m": p.tolist(),
        "position_mm": (p * 1000.0).tolist(),
        "vendor_position_mm": kin.base_to_vendor_position_mm(p, model).tolist(),
        "vendor_joints_rad": [float(v) for v in kin.model_joints_to_vendor(*q)],
        "det_jacobian": float(kin.det_jacobian(q, model)),
        "singularity_distance_m": float(kin.singularity_distance(q, model)),
        "within_limits": bool(kin.within_limits(q, model)),
    }


def _print_human(rep: dict) -> None:
    q, qd = rep["q_rad"], rep["q_deg"]
    x, y, z = rep["position_m"]
    print(f"model      {rep['model']}")
    print("joints     " + "  ".join(f"{n}={a:+.6f} rad ({d:+.3f}°)"
                                    for n, a, d in zip(("θ1", "θ2", "θ3"), q, qd)))
    print(f"tip        x={x:+.6f}  y={y:+.6f}  z={z:+.6f} m   (base frame)")
    hx, hy, hz = rep["vendor_position_mm"]
    j0, j1, j2 = rep["vendor_joints_rad"]
    print(f"vendor     x={hx:+.3f}  y={hy:+.3f}  z={hz:+.3f} mm   (OpenHaptics frame); "
          f"joints j0={j0:+.6f} j1={j1:+.6f} j2={j2:+.6f} rad")
    limits = "yes" if rep["within_limits"] else "NO (θ3 − θ2 is the relative elbow)"
    print(f"limits     within joint limits: {limits}")
    print(f"jacobian   det J = {rep['det_jacobian']:.6g} m³/rad³, "
          f"{rep['singularity_distance_m'] * 1000:.3f} mm from the nearest singularity")


def cmd_fk(args: argparse.Namespace) -> int:
    q = [args.q1, args.q2, args.q3]
    if not all(math.isfinite(v) for v in q):
        return _bad_input(q, "joint angles")
    if args.deg:
        q = [math.radians(v) for v in q]
    if args.vendor:
        q = list(kin.vendor_joints_to_model(*q))
    rep = _pose_report(q, MODELS[args.model])
    g = args.gimbal
    if g is not None:
        if not all(math.isfinite(v) for v in g):
            return _bad_input(g, "gimbal angles")
        g = [math.radians(v) for v in g] if args.deg else list(g)
        if args.vendor:
            from ..frames import vendor_gimbal_to_model
            rep["vendor_gimbal_rad"] = g
            g0, g1, g2 = g
            g = list(vendor_gimbal_to_model(g0, g1, g2, MODELS[args.model]))
        rep.update(_stylus_report(q, g, MODELS[args.model]))
    if args.json:
        print(json.dumps(rep))
    else:
        _print_human(rep)
        if g is not None:
            _print_stylus(rep)
    return 0


def _stylus_report(q, g, model: DeviceModel) -> dict:
    """The stylus pose: orientation (x, y, z, w), stylus axis, pen point."""
    from ..stylus import gimbal_within_limits, stylus_pose
    pose = stylus_pose(q, g, model)
    return {"gimbal_rad": [float(v) for v in g], "quaternion_xyzw": pose.quaternion.tolist(),
            "rotation": pose.rotation.tolist(), "stylus_axis": pose.axis.tolist(),
            "pen_m": pose.pen.tolist(), "gimbal_within_limits": bool(gimbal_within_limits(g, model))}


def _print_stylus(rep: dict) -> None:
    print("gimbal     " + "  ".join(f"{n}={a:+.6f} rad ({math.degrees(a):+.3f}°)"
                                    for n, a in zip(("yaw", "pitch", "roll"), rep["gimbal_rad"]))
          + ("" if rep["gimbal_within_limits"] else "   (outside the gimbal ranges)"))
    print("stylus     q = (x, y, z, w) = (" + ", ".join(f"{v:+.6f}" for v in rep["quaternion_xyzw"]) + ")")
    print("axis       z_s = (" + ", ".join(f"{v:+.6f}" for v in rep["stylus_axis"]) + ")   (toward the pen point)")
    px, py, pz = rep["pen_m"]
    print(f"pen        x={px:+.6f}  y={py:+.6f}  z={pz:+.6f} m   (base frame)")


def cmd_ik(args: argparse.Namespace) -> int:
    p = [args.x, args.y, args.z]
    if not all(math.isfinite(v) for v in p):
        return _bad_input(p, "coordinates")
    model = MODELS[args.model]
    if args.vendor:
        p = kin.vendor_position_mm_to_base(p, model).tolist()
    elif args.mm:
        p = [v / 1000.0 for v in p]
    try:
        q = kin.ik(p, model, args.branch, clamp=args.clamp, limits=args.limits)
    except UnreachableError as e:
        msg = str(e).replace("clamp=True", "--clamp")      # the CLI's spelling of the option
        if args.json:
            print(json.dumps({"error": "unreachable", "message": msg, "target_m": p}))
        else:
            print(f"error: {msg}", file=sys.stderr)
        return 1
    rep = _pose_report(q.tolist(), model)
    rep["target_m"] = p
    rep["branch"] = args.branch
    rep["clamped"] = bool(max(abs(a - b) for a, b in zip(rep["position_m"], p)) > 1e-9)
    if args.json:
        print(json.dumps(rep))
    else:
        if rep["clamped"]:
            print("note       target unreachable: projected onto the reachable set")
        _print_human(rep)
    return 0
