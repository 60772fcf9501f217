"""Recording stylus trajectories: lossless MCAP at the servo rate.

    import hapticbridge as hb
    from hapticbridge import record
    with hb.open("mock://") as dev, dev.record("session.mcap"):
        dev.run(10.0)
    rec = record.load("session.mcap")          # arrays, one row per tick
    record.to_csv(rec, "session.csv")           # or to_npz; columns in EXPORT_COLUMNS
    record.recover("killed.mcap")               # a killed writer's file → complete, indexed MCAP

Topics in the file: ``/omni/state`` (hapticbridge.OmniState, protobuf, every
tick, every field), ``/omni/pose`` (foxglove.PoseInFrame), ``/tf``
(foxglove.FrameTransform base → stylus), ``/omni/joints``
(foxglove.JointStates); metadata: device, model, calibration, layout,
servo_timing, recording. SI units, base frame.

``dev.record(path, profile="ros2")`` writes instead the CRTK topics (``/omni/measured_js``,
``measured_cp``, ``measured_cv``, ``measured_cf``, ``buttons``, ``operating_state``) as ROS 2
CDR messages that ``ros2 bag info`` / ``ros2 bag play`` read; ``load`` reads both
(recording/ros2.py).
"""
from __future__ import annotations

from .recording.layout import FIELDS
from .recording.reader import Recording, RecordingDamagedWarning, RecordingError, load
from .recording.recover import recover
from .recording.recorder import Recorder, device_metadata
from .recording.export import EXPORT_COLUMNS, read_csv, rts_smooth, to_csv, to_npz
from .recording.writer import McapSink, TOPIC_JOINTS, TOPIC_POSE, TOPIC_STATE, TOPIC_TF

__all__ = ["Recorder", "Recording", "RecordingError", "RecordingDamagedWarning", "load", "recover", "FIELDS", "McapSink",
           "device_metadata", "to_csv", "to_npz", "read_csv", "rts_smooth", "EXPORT_COLUMNS",
           "TOPIC_STATE", "TOPIC_POSE", "TOPIC_TF", "TOPIC_JOINTS"]
