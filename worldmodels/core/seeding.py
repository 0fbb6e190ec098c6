"""Every random draw derives from the user's `--seed` through a named key.

`seed_sequence(seed, STAGE, item, ...)` gives an independent NumPy `SeedSequence` per stage and item
(a rollout id, a generation and candidate, ...), so a result never depends on which worker computed
it or in which order.
"""

from __future__ import annotations

import numpy as np

# The first element of every key: which stage (or purpose) the draws are for.
RANDOM_ROLLOUTS = 1
VISION = 2
MODEL = 3
CONTROLLER = 4
TEST = 5


def seed_sequence(seed: int, *key: int) -> np.random.SeedSequence:
    """The seed sequence of `key` under the user's `seed`."""
    return np.random.SeedSequence(entropy=seed, spawn_key=tuple(int(k) for k in key))


def generator(seed: int, *key: int) -> np.random.Generator:
    """A NumPy generator for `key` under `seed`."""
    return np.random.default_rng(seed_sequence(seed, *key))


def int_seed(seed: int, *key: int) -> int:
    """A 31-bit integer seed for `key` under `seed` (for an environment's `reset(seed=)`)."""
    return int(seed_sequence(seed, *key).generate_state(1, np.uint32)[0] >> 1)
