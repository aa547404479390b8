"""Words every layer shares (game, guidance, orchestration, recording, campaigns), defined once here so that no
layer has to import another just to name a side of the game."""

from __future__ import annotations

import enum


class Role(enum.Enum):
    """The side a vehicle plays: pursuers hunt, the one evader escapes."""

    PURSUER = "pursuer"
    EVADER = "evader"


__all__ = ["Role"]
