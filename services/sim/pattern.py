"""A synthetic video source for tests and the scripted fake drone: a moving checkerboard with a frame bar code.

Role: `ScriptedModel` (`services/sim/scripted.py`) feeds it to the wire server as its camera; tests decode the
H.264 and read the bar code back (`read_frame_code`) to tell which frame they got. Pure functions of the frame
index, no threads, no clock. The real camera image is the renderer's (`services/sim/renderer.py`), not this.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np
import numpy.typing as npt

FRAME_WIDTH: Final = 640  # [px] front camera display width
FRAME_HEIGHT: Final = 360  # [px] front camera display height
PATTERN_TILE_PX: Final = (512, 1024)  # [px] (rows, cols) period of the default moving texture
PATTERN_CHECKER_PX: Final = 32  # [px] checkerboard square
PATTERN_NOISE_BLOCK_PX: Final = 16  # [px] noise block
PATTERN_NOISE_AMPLITUDE: Final = 48  # [grey levels]
PATTERN_VELOCITY_PX: Final = (1, 3)  # [px/frame] (down, right) shift of the texture
FRAME_CODE_BITS: Final = 24  # the frame index, drawn as a bar code along the top edge
FRAME_CODE_CELL_PX: Final = 16  # [px] one bar-code cell (survives H.264 at 1.5 Mbit/s)
FRAME_CODE_LEVELS: Final = (16, 235)  # [grey levels] bit 0, bit 1 (video range)

VideoSource = Callable[[int], npt.NDArray[np.uint8]]
"""frame index (0, 1, ...) -> image: gray (360, 640) uint8 or bgr24 (360, 640, 3) uint8."""


class MovingPattern:
    """Default `VideoSource`: a checkerboard plus blocky noise (deterministic, from `seed`), shifted by
    `velocity_px` per frame, with the frame index drawn as a bar code in the top-left corner
    (`read_frame_code`), so a test can tell which frame it decoded. The returned array is reused by the next
    call: copy it to keep it."""

    def __init__(self, seed: int = 0, velocity_px: tuple[int, int] = PATTERN_VELOCITY_PX) -> None:
        rows, cols = PATTERN_TILE_PX
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:rows, 0:cols]
        checker = ((yy // PATTERN_CHECKER_PX + xx // PATTERN_CHECKER_PX) % 2) * 128 + 64
        block = PATTERN_NOISE_BLOCK_PX
        noise = rng.integers(-PATTERN_NOISE_AMPLITUDE, PATTERN_NOISE_AMPLITUDE + 1, (rows // block, cols // block))
        noise = np.kron(noise, np.ones((block, block), dtype=np.int64))
        tile = np.clip(checker + noise, 0, 255).astype(np.uint8)
        self._tiled = np.tile(tile, (2, 2))  # a window at any offset modulo the tile is a plain slice
        self._velocity = velocity_px
        self._out = np.empty((FRAME_HEIGHT, FRAME_WIDTH), dtype=np.uint8)

    def __call__(self, index: int) -> npt.NDArray[np.uint8]:
        rows, cols = PATTERN_TILE_PX
        dy = (index * self._velocity[0]) % rows
        dx = (index * self._velocity[1]) % cols
        out = self._out
        out[:] = self._tiled[dy : dy + FRAME_HEIGHT, dx : dx + FRAME_WIDTH]
        draw_frame_code(out, index)
        return out


def draw_frame_code(image: npt.NDArray[np.uint8], index: int) -> None:
    """Draw `index` (low FRAME_CODE_BITS bits, MSB first) as black/white cells along the top-left edge."""
    cell = FRAME_CODE_CELL_PX
    for bit in range(FRAME_CODE_BITS):
        value = (index >> (FRAME_CODE_BITS - 1 - bit)) & 1
        image[0:cell, bit * cell : (bit + 1) * cell] = FRAME_CODE_LEVELS[value]


def read_frame_code(image: npt.NDArray[np.uint8]) -> int:
    """The frame index drawn by `draw_frame_code`, read back from a decoded gray (or bgr24) image."""
    gray = image if image.ndim == 2 else image.mean(axis=2)
    cell = FRAME_CODE_CELL_PX
    threshold = sum(FRAME_CODE_LEVELS) / 2
    index = 0
    for bit in range(FRAME_CODE_BITS):
        centre = gray[cell // 4 : 3 * cell // 4, bit * cell + cell // 4 : bit * cell + 3 * cell // 4]
        index = (index << 1) | int(float(centre.mean()) > threshold)
    return index


__all__ = ["FRAME_HEIGHT", "FRAME_WIDTH", "MovingPattern", "VideoSource", "draw_frame_code", "read_frame_code"]
