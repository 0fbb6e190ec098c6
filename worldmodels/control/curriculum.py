"""Curriculum learning for the controller (thesis 3.1.4.2).

Episodes are capped at `max_timesteps`, which starts at START and grows by STEP whenever a
generation's best mean reward beats the best seen so far (a worse generation is ignored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class Curriculum:
    max_timesteps: int | None  # None: no curriculum, episodes run to their own end
    step: int = 0
    best: float = -math.inf

    @classmethod
    def from_setting(cls, curriculum: tuple[int, int] | None) -> Curriculum:
        return cls(None) if curriculum is None else cls(curriculum[0], curriculum[1])

    def cap(self, limit: int | None) -> int | None:
        """The step cap of this generation's episodes, within `limit` (None: none)."""
        caps = [c for c in (self.max_timesteps, limit) if c is not None]
        return min(caps) if caps else None

    def update(self, best_mean_reward: float) -> None:
        if best_mean_reward > self.best:
            self.best = best_mean_reward
            if self.max_timesteps is not None:
                self.max_timesteps += self.step
