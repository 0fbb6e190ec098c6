"""RGB and text renderings of a game, and GIF writing.

The image is drawn from tiles like the original viewer: passages, rigid walls, wood, the
three power-ups, bombs (a black ball whose yellow spark grows as it nears explosion), flames,
and the agents as outlined discs in team colours (team 0 = agents 0 and 2 in reds, team 1 =
agents 1 and 3 in blues) with their id + 1 as white dots. Optionally the cells outside one
agent's view are dimmed, as its fog.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache

import numpy as np

from .constants import BOARD_SIZE, Item
from .engine import VIEW, Game

N = BOARD_SIZE
COLOURS = {
    "passage": (222, 216, 196),
    "grid": (200, 193, 170),
    "rigid": (86, 86, 96),
    "rigid_edge": (128, 128, 140),
    "wood": (156, 102, 52),
    "wood_edge": (110, 68, 30),
    "flame_outer": (236, 92, 20),
    "flame_inner": (255, 214, 64),
    "bomb": (24, 24, 24),
    "spark": (255, 200, 40),
    "outline": (30, 30, 30),
    "extra_bomb": (60, 60, 60),
    "incr_range": (240, 150, 0),
    "kick": (40, 160, 70),
    "agents": ((214, 40, 40), (40, 90, 220), (250, 120, 120), (110, 170, 250)),
    "fog": (70, 70, 70),
}


def _disc(cs: int, radius: float, cy: float | None = None, cx: float | None = None) -> np.ndarray:
    y, x = np.mgrid[0:cs, 0:cs] + 0.5
    cy = cs / 2 if cy is None else cy
    cx = cs / 2 if cx is None else cx
    return (y - cy) ** 2 + (x - cx) ** 2 <= radius ** 2


def _diamond(cs: int, radius: float) -> np.ndarray:
    y, x = np.mgrid[0:cs, 0:cs] + 0.5
    return np.abs(y - cs / 2) + np.abs(x - cs / 2) <= radius


@lru_cache(maxsize=8)
def tiles(cs: int) -> np.ndarray:
    """``(14, cs, cs, 3)`` uint8 tiles, one per board value (Fog gets the fog colour)."""
    t = np.zeros((14, cs, cs, 3), np.uint8)
    t[:] = COLOURS["passage"]
    t[:, -1, :] = t[:, :, -1] = COLOURS["grid"]
    edge = max(1, cs // 10)
    t[Item.Rigid] = COLOURS["rigid_edge"]
    t[Item.Rigid, edge:-edge, edge:-edge] = COLOURS["rigid"]
    t[Item.Wood] = COLOURS["wood"]
    t[Item.Wood, :, :edge] = t[Item.Wood, :, -edge:] = COLOURS["wood_edge"]
    for k in range(1, 4):  # planks
        t[Item.Wood, k * cs // 4, :] = COLOURS["wood_edge"]
    t[Item.Bomb][_disc(cs, cs * 0.36)] = COLOURS["bomb"]
    t[Item.Flames] = COLOURS["flame_outer"]
    t[Item.Flames][_diamond(cs, cs * 0.38)] = COLOURS["flame_inner"]
    t[Item.Fog] = COLOURS["fog"]
    # Power-ups: a small bomb (ExtraBomb), an orange diamond (IncrRange), a green boot-ish square.
    t[Item.ExtraBomb][_disc(cs, cs * 0.24)] = COLOURS["extra_bomb"]
    plus = np.zeros((cs, cs), bool)
    plus[cs // 2 - max(1, cs // 16):cs // 2 + max(1, cs // 16), cs // 3:2 * cs // 3] = True
    plus[cs // 3:2 * cs // 3, cs // 2 - max(1, cs // 16):cs // 2 + max(1, cs // 16)] = True
    t[Item.ExtraBomb][plus] = (255, 255, 255)
    t[Item.IncrRange][_diamond(cs, cs * 0.34)] = COLOURS["incr_range"]
    t[Item.Kick, cs // 4:3 * cs // 4, cs // 4:3 * cs // 4] = COLOURS["kick"]
    t[Item.Kick, cs // 2:3 * cs // 4, cs // 4:cs - cs // 8] = COLOURS["kick"]
    body = _disc(cs, cs * 0.36)
    for i in range(4):
        tile = t[Item.Agent0 + i]
        tile[_disc(cs, cs * 0.44)] = COLOURS["outline"]
        tile[body] = COLOURS["agents"][i]
        for k in range(i + 1):  # the agent id as 1..4 white dots
            dot = _disc(cs, max(1.0, cs * 0.06), cy=cs * 0.5, cx=cs * (0.3 + 0.13 * k))
            tile[dot] = (255, 255, 255)
    return t


def render_rgb(game: Game, cell_size: int = 32, fog_agent: int | None = None) -> np.ndarray:
    """The board as an ``(11 * cell_size, 11 * cell_size, 3)`` uint8 image.

    ``fog_agent``: dim the cells outside that agent's 9x9 view.
    """
    t = tiles(cell_size)
    board = np.array(game.board, dtype=np.intp).reshape(N, N)
    cells = t[board]  # (11, 11, cs, cs, 3)
    for b in game.bombs:
        r, c = divmod(b.position, N)
        if board[r, c] == Item.Bomb:  # the fuse's spark grows as the bomb nears explosion
            burnt = 1.0 - min(max(b.life, 1), 10) / 10.0
            spark = _disc(cell_size, max(1.0, cell_size * (0.06 + 0.16 * burnt)),
                          cy=cell_size * 0.3, cx=cell_size * 0.7)
            cells[r, c][spark] = COLOURS["spark"]
        else:  # an agent stands on it: a spark ring shows the bomb under the agent
            ring = _disc(cell_size, cell_size * 0.5) & ~_disc(cell_size, cell_size * 0.44)
            cells[r, c][ring] = COLOURS["spark"]
    if fog_agent is not None:
        outside = ~VIEW[game.agents[fog_agent].position]
        cells[outside] = (cells[outside] * 0.35 + np.array(COLOURS["fog"]) * 0.65).astype(np.uint8)
    return cells.transpose(0, 2, 1, 3, 4).reshape(N * cell_size, N * cell_size, 3)


ANSI_CHARS = {0: ".", 1: "#", 2: "x", 3: "b", 4: "*", 5: "?", 6: "a", 7: "r", 8: "k", 9: "d",
              10: "0", 11: "1", 12: "2", 13: "3"}


def render_ansi(game: Game) -> str:
    """The board as text: ``.`` passage, ``#`` rigid, ``x`` wood, ``b`` bomb, ``*`` flames,
    ``a``/``r``/``k`` power-ups, ``0``-``3`` agents."""
    rows = ["".join(ANSI_CHARS[v] for v in game.board[r * N:(r + 1) * N]) for r in range(N)]
    return "\n".join(rows) + f"\nstep {game.step_count}\n"


def save_gif(frames: Iterable[np.ndarray], path: str, fps: int = 8) -> None:
    """Write RGB frames to an animated GIF (imageio)."""
    import imageio.v3 as iio  # lazy: imageio loads only when a GIF is written

    # The pillow GIF writer takes the frame duration in milliseconds.
    iio.imwrite(path, np.stack(list(frames)), duration=round(1000 / fps), loop=0)
