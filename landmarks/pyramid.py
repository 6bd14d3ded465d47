"""Image pyramid of the paper's detector (section 3.1, step 1.1).

Level 0 is the frame; each next level is the previous one smoothed with a Gaussian (sigma 0.6 by default) and
decimated by 2 (every second row and column, starting at 0). With that decimation a level-L pixel (i, j) sits
exactly on level-0 pixel (2^L i, 2^L j), so in OpenCV's pixel convention (top-left pixel centre at 0, 0)
``x_level0 = x_level * 2**L`` with no half-pixel offset.
"""

from __future__ import annotations

import cv2
import numpy as np


def pyramid_levels(width: int, height: int, min_size: int = 16) -> int:
    """Number of levels, level 0 included: floor(log2(min(width, height) / min_size)), at least 1.

    Integer arithmetic, so 256 / 16 gives exactly 4 levels and 255 / 16 gives 3. Raises ValueError when the
    frame is smaller than ``min_size`` in either direction.
    """
    smaller_side = min(width, height)
    if smaller_side < min_size:
        raise ValueError(f"frame {width}x{height} is too small for the detector: both sides must be at least "
                         f"{min_size} pixels")
    return max(1, (smaller_side // min_size).bit_length() - 1)


def build_pyramid(gray: np.ndarray, n_levels: int, sigma: float = 0.6) -> list[np.ndarray]:
    """``n_levels`` uint8 images: the frame, then Gaussian(sigma) + 2x decimation per level."""
    levels = [gray]
    for _ in range(1, n_levels):
        finer = levels[-1]
        smoothed = cv2.GaussianBlur(finer, (0, 0), sigma) if sigma > 0 else finer
        levels.append(np.ascontiguousarray(smoothed[::2, ::2]))
    return levels
