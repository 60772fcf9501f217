"""One-page summary plot of a recording: 3D stylus path, joint angles, tip
force over time, and the servo period histogram."""
from __future__ import annotations

import os
from typing import Union

import numpy as np

from .reader import Recording

__all__ = ["plot_recording"]


def plot_recording(rec: Recording, out: Union[str, os.PathLike], *, title: str = "", dpi: int = 110) -> str:
    """Render ``rec`` to an image file (PNG, SVG or PDF by extension; none: ``.png`` is
    added); returns the path written."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if len(rec) == 0:
        raise ValueError(f"{rec.path}: the recording holds no ticks to plot")
    t = rec.t - rec.t[0]
    fig = plt.figure(figsize=(13, 9), dpi=dpi)
    dev = rec.metadata.get("device", {})
    head = title or os.path.basename(rec.path)
    sub = f"{dev.get('model', '')} {dev.get('url', '')}  ·  {len(rec)} ticks, {t[-1]:.2f} s"
    if rec.truncated:
        sub += "  ·  TRUNCATED file"
    if rec.gaps:
        sub += f"  ·  {rec.gaps} ticks missing"
    fig.suptitle(f"{head}\n{sub}", fontsize=11)

    ax = fig.add_subplot(2, 2, 1, projection="3d")
    p = rec.position * 1000.0
    step = max(1, len(p) // 5000)
    sc = ax.scatter(p[::step, 0], p[::step, 1], p[::step, 2], c=t[::step], s=2, cmap="viridis")
    ax.scatter(*p[0], color="green", s=30, label="start")
    ax.scatter(*p[-1], color="red", s=30, label="end")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title("stylus tip path (base frame)")
    ax.legend(loc="upper left", fontsize=8)
    fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12, label="t (s)")

    ax = fig.add_subplot(2, 2, 2)
    for i, name in enumerate(("θ1 waist", "θ2 shoulder", "θ3 elbow")):
        ax.plot(t, np.degrees(rec.q[:, i]), lw=1, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("joint angle (deg)")
    ax.set_title("joint angles")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)

    ax = fig.add_subplot(2, 2, 3)
    for i, name in enumerate("xyz"):
        ax.plot(t, rec.force[:, i], lw=1, label=f"F{name}")
    ax.plot(t, np.linalg.norm(rec.force, axis=1), lw=1.2, color="k", label="|F|")
    faults = np.flatnonzero(rec.fault_code != 0)
    if len(faults):
        ax.axvline(t[faults[0]], color="red", ls="--", lw=1, label="fault")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("force (N)")
    ax.set_title("commanded tip force (after safety)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)

    ax = fig.add_subplot(2, 2, 4)
    lockstep = dev.get("clock") == "virtual"
    # host clock periods are the servo loop's real ones; lock-step runs as fast as the CPU
    per = np.diff(rec.t if lockstep else rec.host_t) * 1e6
    timing = rec.metadata.get("servo_timing", {})
    if len(per):
        lo, hi = np.percentile(per, [0.0, 99.9])
        span = max(hi - lo, 20.0)
        ax.hist(per, bins=np.linspace(lo - 0.1 * span, hi + 0.1 * span, 80).tolist(), color="steelblue",
                log=True)
        ax.axvline(np.median(per), color="k", lw=1, label=f"median {np.median(per):.1f} µs")
    lines = [f"{k}: {timing[k]:.1f}" if isinstance(timing.get(k), float) else f"{k}: {timing[k]}"
             for k in ("rate_hz", "period_p50_us", "period_p99_us", "period_p999_us", "period_max_us", "missed")
             if k in timing]
    if lines:
        ax.text(0.98, 0.97, "servo loop\n" + "\n".join(lines), transform=ax.transAxes, ha="right", va="top",
                fontsize=8, family="monospace", bbox=dict(facecolor="white", alpha=0.8, lw=0))
    ax.ticklabel_format(axis="x", useOffset=False)
    ax.set_xlabel("tick-to-tick device time (µs; lock-step)" if lockstep else "tick-to-tick host time (µs)")
    ax.set_ylabel("ticks")
    ax.set_title("servo period histogram")
    ax.legend(fontsize=8, loc="upper left")

    fig.tight_layout(rect=(0, 0, 1, 0.94))
    out = os.fspath(out)
    if not os.path.splitext(out)[1]:
        out += ".png"          # what matplotlib would write: the name said is the file's
    fig.savefig(out)
    plt.close(fig)
    return out
