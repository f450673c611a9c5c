"""The demo clock: which twin epoch a camera shows at a capture time (pure Python: stations import it)."""

from __future__ import annotations

from datetime import datetime


def demo_epoch(when: datetime, epoch_every_s: float, epochs: int, zero: datetime | None) -> int:
    """Epoch shown at `when`: slots of epoch_every_s from `zero` count 0, 1, ... up to the last epoch.

    Without a zero time the slots of the Unix clock cycle through the epochs (same on both boxes).
    """
    if zero is None:
        return int(when.timestamp() // epoch_every_s) % epochs
    return max(0, min(epochs - 1, int((when - zero).total_seconds() // epoch_every_s)))
