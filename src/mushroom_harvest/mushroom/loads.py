"""The result of a virtual load experiment, engine-free (both engines' experiments return it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LoadResponse:
    """Load and response samples of one virtual experiment, one per physics step."""

    load: np.ndarray        # N or N m
    response: np.ndarray    # m or rad (deflection from the rest position)
    von_mises_Pa: np.ndarray
    detach_index: int | None  # physics step at which the root failed, if it did

    def slope(self, fraction: float = 0.8) -> float:
        """Least-squares stiffness over the first ``fraction`` of the attached part."""
        end = len(self.load) if self.detach_index is None else self.detach_index
        n = max(2, int(end * fraction))
        x, y = self.response[:n], self.load[:n]
        return float(np.polyfit(x, y, 1)[0])
