"""Every random draw derives from the user's `--seed` through a named key.

`generator(seed, KEY, item, ...)` gives an independent NumPy generator per kind of draw and item (a
rollout id, a generation and candidate, an episode, ...), so a result never depends on which worker
computed it or in which order. Every `KEY` is named below, in one place: `(stage, purpose)`, then
the items each use appends (in its comment). No key is another's prefix, so no two uses can draw
the same numbers (tests/test_seeding.py checks this, and that the code draws with these names only).
"""

from __future__ import annotations

import numpy as np

# The first element of every key: which stage the draws are for.
RANDOM_ROLLOUTS = 1
VISION = 2
MODEL = 3
CONTROLLER = 4
TEST = 5

# Stage 1 (random_rollouts.py, worldmodels/data/rollouts.py)
ROLLOUT = (RANDOM_ROLLOUTS,)  # + rollout id, then 0 (the environment's seed) or 1 (the actions)
# Stage 2 (vision.py, worldmodels/data/episodes.py, worldmodels/state_reconstruction.py)
VISION_FILE_ORDER = (VISION, 0)  # + epoch: the order of the rollout files
VISION_FRAME_ORDER = (VISION, 1)  # + epoch, chunk: the order of the frames in a chunk
VISION_TRAINING = (VISION, 2)  # torch's generator of the training's own draws (the VAE's z samples)
RECONSTRUCTION_GAMES = (VISION, 3)  # the fresh games of the reconstruction test
# Stage 3 (model.py)
MODEL_BATCHES = (MODEL, 0)  # + epoch: the batches of rollouts of similar lengths
MODEL_Z_SAMPLES = (MODEL, 1)  # + epoch: z ~ N(mu, sigma) for the training inputs
MODEL_HELD_OUT = (MODEL, 2)  # the held-out rollouts
MODEL_SAMPLES_GIF = (MODEL, 3)  # the samples of z_{t+1} decoded in samples/
MODEL_DREAM_GIF = (MODEL, 4)  # the dream under scripted actions in samples/
# Stage 4 (controller.py, worldmodels/pommerman/pair.py, worldmodels/dream_check.py)
CONTROLLER_X0 = (CONTROLLER, 0)  # the CMA-ES's starting mean
CONTROLLER_DREAM_STARTS = (CONTROLLER, 1)  # + generation, candidate, trial: a dream's first z and draws
CONTROLLER_TRIALS = (CONTROLLER, 2)  # + generation, trial: the real episodes' seeds
CONTROLLER_EVAL = (CONTROLLER, 3)  # + generation, episode: the real tests of the mean
CONTROLLER_REAL_GIF = (CONTROLLER, 5)  # + generation: the mean's real episode in samples/
CONTROLLER_CMAES = (CONTROLLER, 6)  # the CMA-ES's own draws
CONTROLLER_DREAM_GIF = (CONTROLLER, 7)  # + generation, 0, 0: the mean's dream in samples/
PAIR_X0 = (CONTROLLER, 8)  # + member: a Pommerman member's starting mean
PAIR_CMAES = (CONTROLLER, 9)  # + member: its CMA-ES's own draws
PAIR_TRIALS = (CONTROLLER, 10)  # + generation, trial: the pair's games
PAIR_EVAL = (CONTROLLER, 11)  # + generation, game: the mean pair against SimpleAgents
PAIR_GIF = (CONTROLLER, 12)  # + generation: the mean pair's game in samples/
DREAM_CHECK = (CONTROLLER, 90)  # + policy, episode: the dream check's games and dreams
# Stage 5 and the reports (test.py, worldmodels/pommerman/pair.py, worldmodels/dnc_vs_lstm.py, compare.py)
TEST_EPISODES = (TEST, 0)  # + episode: the test episodes' seeds
TEST_RANDOM_AGENT = (TEST, 1)  # + episode: the random agent's weights
PAIR_TEST_GAMES = (TEST, 2)  # + game: the pair's test games
PAIR_TEST_RANDOM = (TEST, 3)  # + game: the random pair's weights
DNC_VS_LSTM_GAMES = (TEST, 10)  # the fresh games of the dnc-vs-lstm test
REPORT_BOOTSTRAP = (TEST, 20)  # + interval: the resamples of a comparison's bootstrap (worldmodels/compare.py)

KEYS: dict[str, tuple[int, ...]] = {name: value for name, value in dict(globals()).items()
                                    if name.isupper() and isinstance(value, tuple)}
"""Every key above by its name."""


def seed_sequence(seed: int, key: tuple[int, ...], *items: int) -> np.random.SeedSequence:
    """The seed sequence of `key` (one of the names above) and `items` under the user's `seed`."""
    return np.random.SeedSequence(entropy=seed, spawn_key=tuple(int(k) for k in (*key, *items)))


def generator(seed: int, key: tuple[int, ...], *items: int) -> np.random.Generator:
    """A NumPy generator for `key` and `items` under `seed`."""
    return np.random.default_rng(seed_sequence(seed, key, *items))


def int_seed(seed: int, key: tuple[int, ...], *items: int) -> int:
    """A 31-bit integer seed for `key` and `items` under `seed` (for an environment's `reset(seed=)`)."""
    return int(seed_sequence(seed, key, *items).generate_state(1, np.uint32)[0] >> 1)
