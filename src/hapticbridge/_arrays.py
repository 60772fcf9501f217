"""Input checks shared by the validating array functions (frames, quaternion, stylus)."""
from __future__ import annotations

import numpy as np

__all__ = ["as_vectors"]


def as_vectors(a, name: str, width: int) -> np.ndarray:
    """``a`` as a finite float array of shape (width,) or (N, width); ValueError naming ``name``
    and what is wrong (not numbers, the shape, NaN or inf) otherwise."""
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape ({width},) or (N, {width})") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != width:
        raise ValueError(f"{name} must have shape ({width},) or (N, {width}), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        kind = "NaN" if np.isnan(arr).any() else "inf"
        raise ValueError(f"{name} must be finite: contains {kind}")
    return arr
