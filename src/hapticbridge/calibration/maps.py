"""The calibration map: a transport's raw units ↔ model joint angles, gimbal angles and torques.

Every map is affine per joint, with a sign, an offset in raw units, a scale
and an offset in model units:

    joints:  θi   = sign_i · (raw_i − offset_i) · scale_i + angle_offset_i      (rad)
    gimbal:  γi   = sign_i · (raw_i − offset_i) · scale_i + angle_offset_i      (rad)
    torque:  out_i = sign_i · τi · scale_i   (clamped to ±limit_i, integers for "counts")

Raw joint units (``Transport.joint_units``):
- ``"counts"``: encoder counts; scale = 2π / counts_per_rev (rad/count);
- ``"vendor_rad"``: OpenHaptics joint angles j0..j2: θ1 = −j0, θ2 = j1, θ3 = j2;
- ``"model_rad"``: already model angles (identity).
Gimbal units: ``"counts"`` (potentiometers; ``default_gimbal_count_map``),
``"vendor_rad"`` (γi = sign_i·g_i + offset_i with the model's ``gimbal_signs``
and ``gimbal_offsets``: yaw = g0 + 2π, pitch = g1, roll = g2 by default, see
frames.py), ``"model_rad"``.
Torque units: ``"model_Nm"`` (identity), ``"vendor_mNm"`` ((−τ1, τ2, τ3)·1000),
``"counts"`` (integer motor units: ``scales`` in counts per N·m, required).

Parameters come, later overriding earlier, from the unit's defaults, the
transport's ``calibration_defaults()`` and an optional JSON or TOML file of
the same shape::

    # omni-lab3.toml
    [joints]
    offsets = [12, -7, 3]            # raw units (counts here)
    signs = [1, 1, -1]
    angle_offsets = [0.0, 0.0, 0.0]  # rad
    counts_per_rev = [15000, 15000, 15000]
    [gimbal]
    offsets = [2048, 2048, 2048]
    [torque]
    scales = [1000, 1000, 1000]      # counts per N·m ("counts" torque units)
    limits = [900, 900, 900]         # motor units

The hot-path methods (``read_sample``, ``joints_to_q``, ``gimbal_to_angles``,
``torque_to_motor``) are plain floats and allocate nothing beyond a tuple.
"""
from __future__ import annotations

import json
import math
import os
from math import floor, pi
from typing import Mapping, MutableSequence, Optional, Sequence, Union

from ..errors import CalibrationError
from ..model import OMNI, DeviceModel
from ..types import (JOINT_COUNTS, JOINT_MODEL_RAD, JOINT_VENDOR_RAD, TORQUE_COUNTS,
                    TORQUE_MODEL_NM, TORQUE_VENDOR_MNM)
from .files import _check_params, load_calibration_file

__all__ = ["Calibration", "default_gimbal_count_map", "JOINT_UNITS", "GIMBAL_UNITS", "TORQUE_UNITS"]

JOINT_UNITS = (JOINT_COUNTS, JOINT_VENDOR_RAD, JOINT_MODEL_RAD)
GIMBAL_UNITS = ("counts", "vendor_rad", "model_rad")
TORQUE_UNITS = (TORQUE_MODEL_NM, TORQUE_VENDOR_MNM, TORQUE_COUNTS)


def default_gimbal_count_map(model: DeviceModel = OMNI) -> dict:
    """Potentiometer counts ↔ model gimbal angles when nothing better is known.

    ``model.gimbal_center_count`` reads vendor zero; one count is
    ``model.gimbal_rad_per_count``; then the model's vendor map (``gimbal_signs``,
    ``gimbal_offsets``; frames.py). The simulated device encodes its gimbal with
    exactly this map.
    """
    c = float(model.gimbal_center_count)
    s = float(model.gimbal_rad_per_count)
    return {"signs": [float(v) for v in model.gimbal_signs], "offsets": [c, c, c],
            "scales": [s, s, s], "angle_offsets": [float(v) for v in model.gimbal_offsets]}


def _unit_defaults(model: DeviceModel, joint_units: str, gimbal_units: str, torque_units: str) -> dict:
    one, zero = [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]
    if joint_units == JOINT_COUNTS:
        rpc = 2.0 * pi / model.counts_per_rev
        joints = {"signs": one, "offsets": zero, "scales": [rpc] * 3, "angle_offsets": zero}
    elif joint_units == JOINT_VENDOR_RAD:      # θ1 = −j0, θ2 = j1, θ3 = j2
        joints = {"signs": [-1.0, 1.0, 1.0], "offsets": zero, "scales": one, "angle_offsets": zero}
    elif joint_units == JOINT_MODEL_RAD:
        joints = {"signs": one, "offsets": zero, "scales": one, "angle_offsets": zero}
    else:
        raise CalibrationError(f"unknown joint units {joint_units!r}; known: {', '.join(JOINT_UNITS)}")
    if gimbal_units == "counts":
        gimbal = default_gimbal_count_map(model)
    elif gimbal_units == "vendor_rad":          # γ = sign·g + offset, the model's map (frames.py)
        gimbal = {"signs": [float(v) for v in model.gimbal_signs], "offsets": zero, "scales": one,
                  "angle_offsets": [float(v) for v in model.gimbal_offsets]}
    elif gimbal_units == "model_rad":
        gimbal = {"signs": one, "offsets": zero, "scales": one, "angle_offsets": zero}
    else:
        raise CalibrationError(f"unknown gimbal units {gimbal_units!r}; known: {', '.join(GIMBAL_UNITS)}")
    inf3 = [math.inf] * 3
    torque: dict[str, Optional[list[float]]]
    if torque_units == TORQUE_MODEL_NM:
        torque = {"signs": one, "scales": one, "limits": inf3}
    elif torque_units == TORQUE_VENDOR_MNM:     # τ_vendor = (−τ1, τ2, τ3)·1000
        torque = {"signs": [-1.0, 1.0, 1.0], "scales": [1000.0] * 3, "limits": inf3}
    elif torque_units == TORQUE_COUNTS:
        torque = {"signs": one, "scales": None, "limits": inf3}
    else:
        raise CalibrationError(f"unknown torque units {torque_units!r}; known: {', '.join(TORQUE_UNITS)}")
    return {"joints": dict(joints), "gimbal": dict(gimbal), "torque": dict(torque)}


class Calibration:
    """Raw transport units ↔ model units for one device (see the module docstring).

    Build it with ``Calibration.for_transport(transport, path)`` or directly
    from the three unit names and optional parameter overrides (``params`` is
    a dict shaped like the calibration file).
    """

    def __init__(self, joint_units: str = JOINT_MODEL_RAD, gimbal_units: str = "model_rad",
                 torque_units: str = TORQUE_MODEL_NM, model: DeviceModel = OMNI,
                 params: Optional[Mapping] = None, *, source: str = "calibration parameters",
                 layers: Sequence[tuple[str, Mapping]] = ()) -> None:
        self.joint_units, self.gimbal_units, self.torque_units = joint_units, gimbal_units, torque_units
        self.model = model
        units = {"joint_units": joint_units, "gimbal_units": gimbal_units, "torque_units": torque_units}
        merged = _unit_defaults(model, joint_units, gimbal_units, torque_units)
        self.sources = []
        all_layers = list(layers) + ([(source, params)] if params else [])
        for src, layer in all_layers:
            for section, values in _check_params(layer, src, units).items():
                merged[section].update(values)
            self.sources.append(src)
        if merged["torque"]["scales"] is None:
            raise CalibrationError(
                "torque units 'counts' need torque.scales (motor counts per N·m) from the transport's "
                "calibration_defaults() or a calibration file")
        self.params = merged
        self._compile()

    @classmethod
    def for_transport(cls, transport, path: Union[None, str, os.PathLike] = None) -> "Calibration":
        """The calibration of an (open or not) transport: its units, its
        ``calibration_defaults()`` and, if given, a JSON/TOML file on top."""
        layers = []
        defaults = transport.calibration_defaults()
        if defaults:
            layers.append((f"calibration_defaults() of {type(transport).__name__}", defaults))
        if path is not None:
            layers.append((os.fspath(path), load_calibration_file(path)))
        return cls(transport.joint_units, transport.gimbal_units, transport.torque_units,
                   getattr(transport, "model", OMNI), layers=layers)

    @classmethod
    def from_file(cls, path: Union[str, os.PathLike], joint_units: str, gimbal_units: str,
                  torque_units: str, model: DeviceModel = OMNI) -> "Calibration":
        """A calibration for the given units from one JSON/TOML file."""
        return cls(joint_units, gimbal_units, torque_units, model,
                   layers=[(os.fspath(path), load_calibration_file(path))])

    def to_dict(self) -> dict:
        """The effective parameters, shaped like a calibration file (JSON-ready)."""
        out: dict = {"joint_units": self.joint_units, "gimbal_units": self.gimbal_units,
                     "torque_units": self.torque_units}
        for section, values in self.params.items():
            sec = {}
            for key, vals in values.items():
                if key == "limits" and all(math.isinf(v) for v in vals):
                    continue
                sec[key] = list(vals)
            out[section] = sec
        return out

    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write the effective parameters as a JSON calibration file."""
        with open(os.fspath(path), "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=2)
            f.write("\n")

    def _compile(self) -> None:
        j, g, t = self.params["joints"], self.params["gimbal"], self.params["torque"]
        # joints: θ = a·raw + c with a = sign·scale, c = angle_offset − a·offset
        ja = [s * k for s, k in zip(j["signs"], j["scales"])]
        jc = [ao - a * o for a, o, ao in zip(ja, j["offsets"], j["angle_offsets"])]
        self._ja1, self._ja2, self._ja3 = ja
        self._jc1, self._jc2, self._jc3 = jc
        ga = [s * k for s, k in zip(g["signs"], g["scales"])]
        gc = [ao - a * o for a, o, ao in zip(ga, g["offsets"], g["angle_offsets"])]
        self._ga1, self._ga2, self._ga3 = ga
        self._gc1, self._gc2, self._gc3 = gc
        ta = [s * k for s, k in zip(t["signs"], t["scales"])]
        self._ta1, self._ta2, self._ta3 = ta
        self._tl1, self._tl2, self._tl3 = t["limits"]
        self._integer_torque = self.torque_units == TORQUE_COUNTS

    # -- hot path (plain floats) ----------------------------------------------
    def read_sample(self, sample, raw: MutableSequence, gimbal_out: MutableSequence) -> tuple[float, float, float]:
        """The pipeline's input stage: copy the raw joint readings of ``sample`` (a
        RawSample) into ``raw``, write its gimbal angles (rad) into ``gimbal_out``
        and return the model joint angles (θ1, θ2, θ3) (rad)."""
        j, g = sample.joints, sample.gimbal
        a, b, c = j[0], j[1], j[2]
        raw[0], raw[1], raw[2] = a, b, c
        gimbal_out[0] = self._ga1 * g[0] + self._gc1
        gimbal_out[1] = self._ga2 * g[1] + self._gc2
        gimbal_out[2] = self._ga3 * g[2] + self._gc3
        return (self._ja1 * a + self._jc1, self._ja2 * b + self._jc2, self._ja3 * c + self._jc3)

    def joints_to_q(self, joints: Sequence[float]) -> tuple[float, float, float]:
        """Raw joint readings → model joint angles (θ1, θ2, θ3) (rad, θ3 absolute)."""
        return (self._ja1 * joints[0] + self._jc1,
                self._ja2 * joints[1] + self._jc2,
                self._ja3 * joints[2] + self._jc3)

    def gimbal_to_angles(self, gimbal: Sequence[float]) -> tuple[float, float, float]:
        """Raw gimbal readings → model gimbal angles (yaw, pitch, roll) (rad)."""
        return (self._ga1 * gimbal[0] + self._gc1,
                self._ga2 * gimbal[1] + self._gc2,
                self._ga3 * gimbal[2] + self._gc3)

    def torque_to_motor(self, t1: float, t2: float, t3: float, out: MutableSequence) -> None:
        """Model joint torques (N·m) → motor units, written into ``out[0:3]``
        (clamped to the limits; rounded to int for "counts")."""
        x1, x2, x3 = self._ta1 * t1, self._ta2 * t2, self._ta3 * t3
        l1, l2, l3 = self._tl1, self._tl2, self._tl3
        x1 = l1 if x1 > l1 else (-l1 if x1 < -l1 else x1)
        x2 = l2 if x2 > l2 else (-l2 if x2 < -l2 else x2)
        x3 = l3 if x3 > l3 else (-l3 if x3 < -l3 else x3)
        if self._integer_torque:
            out[0], out[1], out[2] = floor(x1 + 0.5), floor(x2 + 0.5), floor(x3 + 0.5)
        else:
            out[0], out[1], out[2] = x1, x2, x3

    # -- inverses (simulators, emulators, tests) --------------------------------
    def q_to_joints(self, q1: float, q2: float, q3: float) -> tuple[float, float, float]:
        """Model joint angles (rad) → raw joint units (floats; round them for an encoder)."""
        return ((q1 - self._jc1) / self._ja1, (q2 - self._jc2) / self._ja2, (q3 - self._jc3) / self._ja3)

    def angles_to_gimbal(self, yaw: float, pitch: float, roll: float) -> tuple[float, float, float]:
        """Model gimbal angles (rad) → raw gimbal units (floats)."""
        return ((yaw - self._gc1) / self._ga1, (pitch - self._gc2) / self._ga2, (roll - self._gc3) / self._ga3)

    def motor_to_torque(self, values: Sequence[float]) -> tuple[float, float, float]:
        """Motor units → model joint torques (N·m)."""
        return (values[0] / self._ta1, values[1] / self._ta2, values[2] / self._ta3)

    def __repr__(self) -> str:
        src = f" from {', '.join(self.sources)}" if self.sources else ""
        return (f"<Calibration joints={self.joint_units} gimbal={self.gimbal_units} "
                f"torque={self.torque_units}{src}>")
