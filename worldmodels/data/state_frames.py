"""Raw Pommerman frames as the no-vision Model sees them, and how right a predicted frame is
(thesis 4.3.1.3, 4.3.2.2).

The no-vision Models read and predict the 375-integer frame of `envs.pommerman.frame` directly.
For the network every integer is mapped linearly from the range of its field onto [0, 1]
(`scale`): board 0..13, bomb blast strength 0..4, bomb life 0..9, position 0..10, ammo 0..10,
blast strength 2..4, can kick 0..1, teammate and enemies 10..13, alive slot i 0..10+i. So each
target lies in [0, 1] and no field weighs more in the squared error for its range alone (the
thesis does not say how it scaled the frame). `decode` maps a prediction back: unscale, round to
the nearest integer the value can take (clipped to the field's range; alive's slots to 0 or 10 + i
and the bomb blast strengths to 0, 2, 3 or 4, skipping the impossible integers between).

The dnc-vs-lstm test (4.3.2.2) compares a decoded prediction of s_{t+1} with the real s_{t+1},
part by part, "comparing the integer values for equality": a part is correct when every integer
in it is right (`part_correct`); `value_share` also gives the share of its integers that are
right. The parts, in the thesis's order (`PARTS`): position (both coordinates), whether the
position matches the board (the board holds the agent at its position, in the prediction exactly
when in the real frame), ammo, blast strength, can kick, teammate, enemies (both), bomb blast
(the 121-cell map of bomb blast strengths), bomb life (its 121-cell map) and alive (the four
slots). The uniform random guess of Figure 5.4 draws every integer uniformly from the values its
field can take (`VALUES`); `random_expectation` gives its expected scores exactly.
"""

from __future__ import annotations

import numpy as np

from envs.pommerman import constants as C
from envs.pommerman.frame import FRAME_LAYOUT, FRAME_SIZE
from envs.pommerman.render import tiles

BOARD_VALUES = tuple(range(int(C.Item.Agent3) + 1))  # 0 Passage .. 13 Agent3 (5 = Fog)
AGENT_VALUES = tuple(range(int(C.Item.Agent0), int(C.Item.Agent3) + 1))

# The integers each value of a field can take (a bomb's strength is its layer's, 2..4; observers
# see a bomb's life from 9 down to 1; 0 means no bomb, or a dead agent's slot of `alive`).
VALUES: dict[str, tuple[tuple[int, ...], ...]] = {
    "board": (BOARD_VALUES,),
    "bomb_blast_strength": ((0, *range(C.DEFAULT_BLAST_STRENGTH, C.MAX_BLAST_STRENGTH + 1)),),
    "bomb_life": (tuple(range(C.DEFAULT_BOMB_LIFE + 1)),),
    "position": (tuple(range(C.BOARD_SIZE)),),
    "ammo": (tuple(range(C.MAX_AMMO + 1)),),
    "blast_strength": (tuple(range(C.DEFAULT_BLAST_STRENGTH, C.MAX_BLAST_STRENGTH + 1)),),
    "can_kick": ((0, 1),),
    "teammate": (AGENT_VALUES,),
    "enemies": (AGENT_VALUES,),
    "alive": tuple((0, int(C.Item.Agent0) + i) for i in range(C.NUM_AGENTS)),  # one tuple per slot
}


def _per_value() -> list[tuple[int, ...]]:
    """The possible integers of each of the 375 values of a frame."""
    table: list[tuple[int, ...]] = [()] * FRAME_SIZE
    for field, sl in FRAME_LAYOUT.items():
        options = VALUES[field]
        for k, index in enumerate(range(sl.start, sl.stop)):
            table[index] = options[k] if len(options) > 1 else options[0]
    return table


_TABLE = _per_value()
FRAME_LOW = np.array([min(v) for v in _TABLE], np.float32)  # (375,)
FRAME_HIGH = np.array([max(v) for v in _TABLE], np.float32)  # (375,)
CHOICES = np.array([len(v) for v in _TABLE], np.int64)  # (375,) how many integers each value can take
_CHOICE_TABLE = np.array([v + (v[-1],) * (CHOICES.max() - len(v)) for v in _TABLE], np.int64)  # (375, 14)

# The scored parts of thesis 4.3.2.2, in its order: name -> label (Figure 5.4).
PARTS: dict[str, str] = {
    "position": "position",
    "position_on_board": "position matches board",
    "ammo": "ammo",
    "blast_strength": "blast strength",
    "can_kick": "can kick",
    "teammate": "teammate",
    "enemies": "enemies",
    "bomb_blast_strength": "bomb blast",
    "bomb_life": "bomb life",
    "alive": "alive",
}


def scale(states: np.ndarray) -> np.ndarray:
    """`states` (..., 375) integers -> (..., 375) float32 in [0, 1]: (s - low) / (high - low) per value."""
    return ((np.asarray(states, np.float32) - FRAME_LOW) / (FRAME_HIGH - FRAME_LOW)).astype(np.float32)


def _gapped() -> list[tuple[np.ndarray, np.ndarray]]:
    """(columns, their sorted possible values) for the values whose integers have gaps: the bomb blast
    strengths (0, 2, 3, 4) and each slot of alive (0 or 10 + i)."""
    groups: dict[tuple[int, ...], list[int]] = {}
    for index, options in enumerate(_TABLE):
        if options != tuple(range(options[0], options[-1] + 1)):
            groups.setdefault(options, []).append(index)
    return [(np.array(columns), np.array(options, np.float64)) for options, columns in groups.items()]


_GAPPED = _gapped()


def decode(x: np.ndarray) -> np.ndarray:
    """The inverse of `scale` for a prediction: (..., 375) float -> int64, unscaled and rounded to the
    nearest integer the value can take (the nearest integer in its range; where the possible integers
    have gaps, as alive's 0 or 10 + i, the nearest of them)."""
    values = np.asarray(x, np.float64) * (FRAME_HIGH - FRAME_LOW) + FRAME_LOW
    out = np.clip(np.rint(values), FRAME_LOW, FRAME_HIGH)
    for columns, options in _GAPPED:
        midpoints = (options[1:] + options[:-1]) / 2
        out[..., columns] = options[np.searchsorted(midpoints, values[..., columns])]
    return out.astype(np.int64)


def own_value(real: np.ndarray) -> np.ndarray:
    """(N,) the board value of the agent whose view each real frame (N, 375) is: its teammate's partner."""
    teammate = real[:, FRAME_LAYOUT["teammate"].start].astype(np.int64)
    return int(C.Item.Agent0) + (teammate - int(C.Item.Agent0) + 2) % C.NUM_AGENTS


def on_board(frames: np.ndarray, own: np.ndarray) -> np.ndarray:
    """(N,) bool: the board of each frame (N, 375) holds the agent `own` (N,) at the frame's position."""
    row, col = (np.clip(frames[:, FRAME_LAYOUT["position"].start + k], 0, C.BOARD_SIZE - 1) for k in (0, 1))
    return frames[np.arange(len(frames)), FRAME_LAYOUT["board"].start + row * C.BOARD_SIZE + col] == own


def part_correct(predicted: np.ndarray, real: np.ndarray) -> np.ndarray:
    """(N, P) bool: part p of predicted frame n equals the real one in every integer (P = len(PARTS)).

    `predicted`, `real`: (N, 375) integer frames (decode a Model's output first).
    """
    own = own_value(real)
    columns = []
    for part in PARTS:
        if part == "position_on_board":
            columns.append(on_board(predicted, own) == on_board(real, own))
        else:
            sl = FRAME_LAYOUT[part]
            columns.append((predicted[:, sl] == real[:, sl]).all(1))
    return np.stack(columns, 1)


def value_share(predicted: np.ndarray, real: np.ndarray) -> np.ndarray:
    """(N, P) float: the share of part p's integers that frame n predicts right (the matching test
    counts as one value)."""
    correct = part_correct(predicted, real).astype(np.float64)
    for p, part in enumerate(PARTS):
        if part != "position_on_board":
            sl = FRAME_LAYOUT[part]
            correct[:, p] = (predicted[:, sl] == real[:, sl]).mean(1)
    return correct


def random_frames(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 375) int64 uniform random guesses: every integer drawn uniformly from its possible values."""
    picks = rng.integers(0, CHOICES, size=(n, FRAME_SIZE))  # (n, 375)
    return _CHOICE_TABLE[np.arange(FRAME_SIZE), picks]


def random_expectation(real: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The expected `part_correct` and `value_share` (each (N, P)) of a uniform random guess.

    A part of independent uniform integers is right with probability prod 1 / choices, each of its
    integers with mean(1 / choices). The guessed board holds the agent at the guessed position with
    probability 1/14 (the cell is one of the 14 board values, whatever the position), so the matching
    test agrees with the real frame with probability 1/14 where the real agent is on the board and
    13/14 where it is not (dead).
    """
    n = len(real)
    part, share = np.empty((n, len(PARTS))), np.empty((n, len(PARTS)))
    for p, name in enumerate(PARTS):
        if name == "position_on_board":
            hit = 1.0 / len(BOARD_VALUES)
            part[:, p] = share[:, p] = np.where(on_board(real, own_value(real)), hit, 1.0 - hit)
        else:
            chance = 1.0 / CHOICES[FRAME_LAYOUT[name]]
            part[:, p], share[:, p] = np.prod(chance), np.mean(chance)
    return part, share


def board_images(frames: np.ndarray, cell_size: int = 8) -> np.ndarray:
    """(N, 11 cs, 11 cs, 3) uint8 pictures of the boards of integer frames (N, 375), for sample collages."""
    boards = np.clip(frames[:, FRAME_LAYOUT["board"]], 0, len(BOARD_VALUES) - 1).reshape(-1, C.BOARD_SIZE, C.BOARD_SIZE)
    cells = tiles(cell_size)[boards]  # (N, 11, 11, cs, cs, 3)
    return cells.transpose(0, 1, 3, 2, 4, 5).reshape(len(frames), C.BOARD_SIZE * cell_size, C.BOARD_SIZE * cell_size, 3)
