"""The simulated OMNI: rigid-body physics, encoders, gimbal, buttons and hand models.

    from hapticbridge.sim import SimulatedOmni, CircleHand
    sim = SimulatedOmni(seed=1)
    sim.set_hand(CircleHand(center=sim.tip_position(), radius=0.02, freq=0.5))
    for _ in range(1000):
        sim.step(0.001, (0.0, 0.0, 0.0))     # one servo tick, motor torques in N·m

Independent of any transport: ``mock://`` (transports/mock.py) and the
firmware emulator both serve it. The emulator's parts: the firmware logic
(sim/firmware.py), its links and their framing (sim/links.py), the firmware
thread and ``hb.emulate`` (sim/emulator.py), the child process and its JSON
control (sim/emulator_process.py).
"""
from .hand import (CircleHand, FigureEightHand, Hand, NoHand, PressHand, RecordedHand, StillHand,
                   press)
from .omni import DEFAULT_Q0, SimulatedOmni

__all__ = ["SimulatedOmni", "DEFAULT_Q0", "Hand", "StillHand", "CircleHand", "FigureEightHand",
           "RecordedHand", "PressHand", "NoHand", "press"]
