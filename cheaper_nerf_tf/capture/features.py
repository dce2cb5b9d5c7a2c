"""A rung's features and verified matches, in a pycolmap database, and what is done
about photos whose keypoints read as blurred.

    match_photos(db, folder, names, ..., options) -> (keypoint sigma px, matches used)
    sharpen_photos(folder, names, out, long_side) -> out

Blur halves what SIFT can locate: on fern blurred with a 3-px Gaussian the keypoints'
noise (capture/noise.py) rose from 0.30 to 0.70 px, a third of the sparse points were
left, and the worst camera sat on the 2% bar (1.86-2.41% of the spread over five seeds).
The same photos through an unsharp mask before extraction: 0.82-1.22%
(docs/lab-notebook.md). The mask moves no pixel, so the keypoints are positions in the
photos themselves; only the features are found on the sharpened copies, and the scene
is written from the photos as they came.
"""

from __future__ import annotations

import os
from typing import Sequence, Tuple

from cheaper_nerf_tf.capture import ladder, noise

EXHAUSTIVE_MAX = 100  # images; sequential matching beyond (a video-like capture)
# keypoint noise (pixels of the image features are found on) above which the photos
# are sharpened and matched again: fern's sharp copies read 0.30-0.38, its 8x-upscaled
# phone copies 0.50, the 3-px blur 0.70
BLURRED_SIGMA_PX = 0.6
SHARPEN_RADIUS_PX = 2.0  # of the unsharp mask, in the features' pixels
SHARPEN_PERCENT = 300


def match_photos(db: str, folder: str, names: Sequence[str], camera_model: str,
                 long_side: int, extract, matching, verify) -> Tuple[float, int]:
    """Write into a new database db the photos' SIFT features and verified matches with
    a rung's pycolmap options (ladder.options); the keypoints' noise in the features'
    pixels and the matches it is read from (noise.keypoint_sigma)."""
    import pycolmap

    if os.path.exists(db):
        os.remove(db)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    # the photos enter the database in name order first: the extractor's threads would
    # otherwise number them in the order they finish
    pycolmap.Database.open(db).close()  # creates it
    pycolmap.import_images(db, folder, camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=list(names), options=reader)
    pycolmap.extract_features(db, folder, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extract, device=pycolmap.Device.cpu)
    match = pycolmap.match_exhaustive if len(names) <= EXHAUSTIVE_MAX else \
        pycolmap.match_sequential
    match(db, matching_options=matching, verification_options=verify,
          device=pycolmap.Device.cpu)
    sigma, used = noise.keypoint_sigma(db)
    return sigma / max(1.0, long_side / ladder.MAX_FEATURE_IMAGE_SIZE), used


def sharpen_photos(folder: str, names: Sequence[str], out: str, long_side: int) -> str:
    """out holding every photo through an unsharp mask of SHARPEN_RADIUS_PX in the
    features' pixels (scaled up for photos larger than those), same names and sizes."""
    from PIL import Image, ImageFilter

    radius = SHARPEN_RADIUS_PX * max(1.0, long_side / ladder.MAX_FEATURE_IMAGE_SIZE)
    mask = ImageFilter.UnsharpMask(radius=radius, percent=SHARPEN_PERCENT, threshold=0)
    os.makedirs(out, exist_ok=True)
    for name in names:
        with Image.open(os.path.join(folder, name)) as im:
            jpeg = name.lower().endswith((".jpg", ".jpeg"))
            im.convert("RGB").filter(mask).save(os.path.join(out, name),
                                                **({"quality": 95} if jpeg else {}))
    return out
