"""GIFs and image collages of frames, written atomically like every artefact (and, with `tensorboard`
installed, to the stage's event files: `worldmodels.core.tensorboard`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from worldmodels.core import tensorboard
from worldmodels.core.artefacts import atomic_write


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscaling of (..., H, W, C) frames by an integer factor, for viewing."""
    if scale == 1:
        return frames
    return frames.repeat(scale, axis=-3).repeat(scale, axis=-2)


def write_gif(path: str | os.PathLike, frames: np.ndarray, fps: float = 30.0, scale: int = 1) -> Path:
    """Write (T, H, W, 3) uint8 frames as a looping GIF at `fps` frames per second."""
    import imageio.v3 as iio  # lazy: imageio loads only when an image is written

    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"write_gif: expected (T, H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}")
    path = Path(path)
    # Encoded in memory, then written: a write that fails (a full disk, `ulimit -f`) inside the
    # imageio plugin failed again in its __del__, printing a traceback after the one-line error.
    data = iio.imwrite("<bytes>", upscale(frames, scale), extension=".gif", duration=1000.0 / fps, loop=0)
    with atomic_write(path) as temporary:
        temporary.write_bytes(data)
    tensorboard.log_media(path, frames)
    return path


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as PNG."""
    import imageio.v3 as iio  # lazy: imageio loads only when an image is written

    path = Path(path)
    data = iio.imwrite("<bytes>", np.asarray(image, np.uint8), extension=".png")  # as write_gif
    with atomic_write(path) as temporary:
        temporary.write_bytes(data)
    tensorboard.log_media(path, np.asarray(image, np.uint8))
    return path


def collage(rows: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Tile rows of (N, H, W, 3) frames into one image with `pad` white pixels between tiles."""
    height, width = rows[0].shape[1:3]
    columns = max(len(row) for row in rows)
    image = np.full((len(rows) * (height + pad) + pad, columns * (width + pad) + pad, 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for c, frame in enumerate(row):
            y, x = pad + r * (height + pad), pad + c * (width + pad)
            image[y:y + height, x:x + width] = frame
    return image
