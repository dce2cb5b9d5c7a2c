"""The pixels both sides of a peer comparison are scored on: PATCHES square patches of
SIZE pixels in each held-out photo, at positions drawn from the photo's place in the
test split alone (numpy's PCG64, the same in any virtualenv), so that ours and a peer
render exactly the same pixels. Pure numpy: the peer's virtualenv imports it too."""

import numpy as np

PATCHES, SIZE = 4, 64


def corners(position: int, height: int, width: int) -> np.ndarray:
    """[PATCHES, 2] (row, column) of each patch's top-left pixel in test view `position`."""
    rng = np.random.default_rng(1000 + int(position))
    return np.stack([rng.integers(0, height - SIZE + 1, PATCHES),
                     rng.integers(0, width - SIZE + 1, PATCHES)], -1)


def pixel_centres(position: int, height: int, width: int) -> np.ndarray:
    """[PATCHES, SIZE, SIZE, 2] (row + 0.5, column + 0.5) of every patch pixel."""
    out = []
    for r, c in corners(position, height, width):
        rows, cols = np.meshgrid(np.arange(r, r + SIZE), np.arange(c, c + SIZE),
                                 indexing="ij")
        out.append(np.stack([rows, cols], -1) + 0.5)
    return np.stack(out).astype(np.float64)


def crop(image: np.ndarray, position: int) -> np.ndarray:
    """[PATCHES, SIZE, SIZE, C] the patches of an image [H, W, C]."""
    h, w = image.shape[:2]
    return np.stack([image[r:r + SIZE, c:c + SIZE] for r, c in corners(position, h, w)])
