"""`NoFilter`: executes the nominal action unchanged (the unfiltered baseline).

The nominal is still validated like every filter's (shape, finite, inside [-1, 1]) and a chunk
(H, A) still yields its first action. Observations too (`SafetyFilter.check_obs`): a uint8
(S, S, 3) image and a finite (P,) proprio, S and P as given (None: any size), so the unfiltered
row refuses what every other row refuses. It keeps no world-model state and reports no values;
for an unfiltered run that records values, use ``LeastRestrictiveFilter(..., eps=-math.inf)``.
"""

from __future__ import annotations

import numpy as np
import torch

from latentshield.config import integer
from latentshield.filters.base import Decision, SafetyFilter


class NoFilter(SafetyFilter):
    """Pass the nominal through."""

    kind = "none"

    def __init__(self, action_dim: int, *, image_size: int | None = None,
                 proprio_dim: int | None = None) -> None:
        for name, value, low in (("action_dim", action_dim, 1), ("image_size", image_size, 1),
                                 ("proprio_dim", proprio_dim, 0)):
            if value is not None or name == "action_dim":
                integer(low, what=f"an integer ≥ {low}")(name, value)
        self._action_dim = action_dim
        self._image_size = image_size
        self._proprio_dim = proprio_dim

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def image_size(self) -> int | None:
        return self._image_size

    @property
    def proprio_dim(self) -> int | None:
        return self._proprio_dim

    def _decide(self, obs: dict[str, np.ndarray], nominal: torch.Tensor) -> Decision:
        return Decision(action=nominal)
