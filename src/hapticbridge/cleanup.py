"""What must be closed at interpreter exit: one registry, one ``atexit`` hook.

Devices (thread and process mode), recordings and vendor transports register
here while they are open (weakly: a collected object is simply gone) and
unregister when they close. At exit the recordings stop first (they read the
device's statistics), then the devices close (forces zeroed), then any
transport still open without a device.
"""
from __future__ import annotations

import atexit
import weakref
from typing import Any, Callable

__all__ = ["STAGES", "track", "untrack", "close_all"]

#: the exit order: recordings, then devices, then transports
STAGES = ("recording", "device", "transport")

# one weak set a stage; each entry's closer is a plain function of the object (no bound
# method, which would keep the object alive)
_live: "dict[str, weakref.WeakKeyDictionary[Any, Callable[[Any], None]]]" = {
    stage: weakref.WeakKeyDictionary() for stage in STAGES}


def track(obj: Any, stage: str, close: Callable[[Any], None]) -> None:
    """Call ``close(obj)`` at interpreter exit unless ``untrack(obj)`` comes first."""
    _live[stage][obj] = close


def untrack(obj: object) -> None:
    """``obj`` is closed: nothing to do for it at exit."""
    for entries in _live.values():
        entries.pop(obj, None)


@atexit.register
def close_all() -> None:
    """Close everything still registered, stage by stage; errors are ignored (exiting anyway)."""
    for stage in STAGES:
        for obj, close in list(_live[stage].items()):
            try:
                close(obj)
            except Exception:  # noqa: BLE001 - a close at exit must not stop the others
                pass
            _live[stage].pop(obj, None)
