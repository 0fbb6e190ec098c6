"""The random policy of the rollouts (thesis 3.1.1, Algorithm 1).

Algorithm 1 as printed inverts two tests: line 2 would repeat the previous action with probability
1/10 where the text says 9/10, and line 10 would keep a drawn value only when it is a multiple of
the number of actions, which makes every CarRacing action zero (and `force_actions` loop forever).
We follow the text and the working reading of line 10: a drawn integer r is kept unless
`r mod len(low) == 0`, and a single discrete action (Pommerman's) keeps every draw (docs/stages.md,
deviation 1).
"""

from __future__ import annotations

import numpy as np


def generate_action(low: np.ndarray, high: np.ndarray, prev_action: np.ndarray | None,
                    rng: np.random.Generator, balance_no_actions: bool = False,
                    force_actions: bool = False, repeat_probability: float = 0.9) -> np.ndarray:
    """One action of Algorithm 1.

    Args:
      low, high: `(A,)` lowest and highest value of each action; integers in `[low, high]` are drawn.
      prev_action: `(A,)` the previous action, or None at the first step.
      rng: the generator every draw comes from.
      balance_no_actions: all-0 and all-1 both mean "no action" (Take Cover); redraw one of them half
        the time, so that "no action" is as likely as each other action (thesis 4.2.1.1).
      force_actions: never return the all-zero action (CarRacing: keep the car moving, 4.1.1.1).
      repeat_probability: chance of repeating `prev_action` (9/10: frames progress quickly, so an
        action taken once has little effect).

    Returns:
      `(A,)` float32 action.
    """
    if prev_action is not None and rng.random() < repeat_probability:  # lines 2-4
        return prev_action
    size = len(low)
    action = np.zeros(size, np.float32)  # line 6
    while True:  # line 7
        draws = rng.integers(low, high, endpoint=True)  # lines 8-9: one integer per action
        # Line 10; with a single (discrete) action, as Pommerman's, every r mod 1 is 0 and the rule
        # would always stand still, so a single action keeps its draw.
        keep = draws % size != 0 if size > 1 else np.ones(1, bool)
        action[keep] = draws[keep]  # line 11
        no_action = not action.any() or bool((action == 1).all())
        if balance_no_actions and no_action and rng.integers(2) == 0:  # lines 12-14
            action[:] = 0
            continue
        if force_actions and not action.any():  # lines 15-16
            continue
        return action  # lines 17-18


class RandomPolicy:
    """Algorithm 1 with its state (the previous action), one instance per episode."""

    def __init__(self, low, high, rng: np.random.Generator, balance_no_actions: bool = False,
                 force_actions: bool = False, repeat_probability: float = 0.9):
        self.low = np.asarray(low, np.int64)
        self.high = np.asarray(high, np.int64)
        if self.low.shape != self.high.shape or (self.low > self.high).any():
            raise ValueError(f"RandomPolicy: bad action bounds low={low}, high={high}")
        if force_actions and not self.high.any() and not self.low.any():
            raise ValueError("RandomPolicy: force_actions needs a non-zero action in [low, high]")
        self.rng = rng
        self.balance_no_actions = balance_no_actions
        self.force_actions = force_actions
        self.repeat_probability = repeat_probability
        self.prev_action: np.ndarray | None = None

    def __call__(self) -> np.ndarray:
        self.prev_action = generate_action(self.low, self.high, self.prev_action, self.rng,
                                           self.balance_no_actions, self.force_actions,
                                           self.repeat_probability)
        return self.prev_action
