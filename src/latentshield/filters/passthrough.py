"""`NoFilter`: executes the nominal action unchanged (the unfiltered baseline).

The nominal is still validated like every filter's (shape, finite, inside [-1, 1]) and a chunk
(H, A) still yields its first action. It keeps no world-model state and reports no values; for
an unfiltered run that records values, use ``LeastRestrictiveFilter(..., eps=-math.inf)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from latentshield.filters.base import Decision, SafetyFilter


class NoFilter(SafetyFilter):
    """Pass the nominal through."""

    kind = "none"

    def __init__(self, action_dim: int) -> None:
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive integer, got {action_dim!r}")
        self._action_dim = action_dim

    @property
    def action_dim(self) -> int:
        return self._action_dim

    def reset(self, obs: Mapping[str, Any]) -> None:
        if not isinstance(obs, Mapping):
            raise ValueError(f"obs must be a mapping, got {type(obs).__name__}")

    def _decide(self, obs: Mapping[str, Any], nominal: torch.Tensor) -> Decision:
        return Decision(action=nominal)
