"""How precisely a photo set's keypoints are located, read from its verified matches.

make poses logs it before mapping, and sharpens the photos for features where it says
they are blurred (capture/features.py): fern's sharp photos read 0.30-0.38 px, the same
blurred (sigma 3 px) 0.7, with cameras 2-3 times further off (docs/lab-notebook.md).
Each inlier match's Sampson distance to its pair's epipolar geometry is, to first
order, the distance of the match from a consistent one, |N(0, sigma)| for keypoint noise
sigma per coordinate, so sigma ~ 1.4826 * the median over all matches (the median
absolute deviation, robust to the outliers RANSAC let through). As the mapper's
reprojection threshold (a multiple of sigma) it did not help: half-size and
low-contrast fern read the same sigma but want thresholds 40% apart.

    sampson_distances(F [3, 3], x1 [M, 2], x2 [M, 2]) -> [M]
    keypoint_sigma(database path) -> (sigma in pixels, matches used)
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

MAD_TO_SIGMA = 1.4826  # sigma of a Gaussian / the median of its absolute value
MIN_PAIR_INLIERS = 15  # pairs with fewer are too weak to tell noise from error


def sampson_distances(fundamental: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """[M] first-order geometric distances (pixels) of matches x1 <-> x2 [M, 2] from the
    epipolar constraint x2^T F x1 = 0."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    fx1, ftx2 = h1 @ fundamental.T, h2 @ fundamental  # epipolar lines in image 2, 1
    residual = np.sum(h2 * fx1, 1)
    gradient = fx1[:, 0] ** 2 + fx1[:, 1] ** 2 + ftx2[:, 0] ** 2 + ftx2[:, 1] ** 2
    return np.abs(residual) / np.sqrt(np.maximum(gradient, 1e-300))


def _fundamental(geometry, camera) -> np.ndarray:
    """[3, 3] F of a verified pair, or None for one verified by a homography only.
    COLMAP stores F for uncalibrated pairs and E for pairs with a prior focal length;
    E was estimated in the prior camera's normalised coordinates, so F = K^-T E K^-1."""
    f = np.asarray(geometry.F, np.float64)
    if f.shape == (3, 3) and np.any(f):
        return f
    e = np.asarray(geometry.E, np.float64)
    if e.shape != (3, 3) or not np.any(e):
        return None
    inv_k = np.linalg.inv(np.asarray(camera.calibration_matrix(), np.float64))
    return inv_k.T @ e @ inv_k


def keypoint_sigma(database: str) -> Tuple[float, int]:
    """(sigma, matches): the keypoint noise in pixels of the photos (see the module
    docstring) and how many inlier matches it was read from; (nan, 0) without any."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        images = {im.image_id: im for im in db.read_all_images()}
        keypoints = {}
        distances = []
        for pair_id, geometry in zip(*db.read_two_view_geometries()):
            matches = np.asarray(geometry.inlier_matches)
            if len(matches) < MIN_PAIR_INLIERS:
                continue
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            if images[id1].camera_id != images[id2].camera_id:
                continue  # one shared camera is what make poses builds; E needs one K
            f = _fundamental(geometry, cameras[images[id1].camera_id])
            if f is None:
                continue
            for i in (id1, id2):
                if i not in keypoints:
                    keypoints[i] = np.asarray(db.read_keypoints(i), np.float64)[:, :2]
            distances.append(sampson_distances(f, keypoints[id1][matches[:, 0]],
                                               keypoints[id2][matches[:, 1]]))
    finally:
        db.close()
    if not distances:
        return float("nan"), 0
    d = np.concatenate(distances)
    return MAD_TO_SIGMA * float(np.median(d)), len(d)
