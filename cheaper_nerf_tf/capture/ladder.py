"""How hard structure from motion tries: a ladder of pycolmap settings, cheap to dear.

Each rung is tried only when the ones below it registered fewer than 90% of the photos:
  default        COLMAP's defaults (fern registers here)
  denser SIFT    16384 features, a lower peak threshold (more features on low texture),
                 domain-size pooling and affine shapes, and on small photos a finer
                 octave; 400 initialisation trials and fewer inliers asked of the first
                 pair and of each next image
  densest SIFT   32768 features at half that threshold again
  weak overlap   the densest features, guided matching (a second, geometry-guided pass
                 that finds matches the ratio test dropped), and the mapper's inlier
                 floors lowered once more, for photos with large baselines
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

# features are found on the photo scaled to at most this many pixels on its longer side
# (COLMAP's default is 3200): a 4000x3000 phone photo costs what a 1600x1200 one does,
# and its keypoints are mapped back to full size
MAX_FEATURE_IMAGE_SIZE = 1600
# the reprojection error (in pixels of the image the features were found on) beyond which
# the mapper drops an observation and does not triangulate: COLMAP's 4 px is meant for
# multi-megapixel photos; on fern at 252 pixels wide it let the camera centres drift by
# 4% of their spread, 1.6% with 1 px (docs/lab-notebook.md)
MAX_ERROR_PX = 1.0
# photos smaller than this on their longer side get one more octave, at 4x, on the rungs
# above the default (COLMAP's first octave is at 2x): on lego_200's renders at 200 px it
# doubled the points and cut the worst camera's centre error from 2.1-2.9% of the spread
# to 0.7% (docs/lab-notebook.md); at the default rung it cost fern at 252 px its first
# pair, so the default keeps COLMAP's pyramid
FINE_OCTAVE_BELOW = 400


@dataclasses.dataclass(frozen=True)
class Rung:
    name: str
    max_features: int = 8192
    peak_threshold: float = 0.02 / 3  # COLMAP's default
    dsp_affine: bool = False
    guided: bool = False
    init_trials: int = 200
    min_matches: int = 15
    init_inliers: int = 100
    abs_pose_inliers: int = 30
    fine_octave: bool = False  # one more octave on photos under FINE_OCTAVE_BELOW px

    def describe(self) -> str:
        if self.name == "default":
            return "COLMAP's defaults"
        extra = ", domain-size pooling, affine shapes" if self.dsp_affine else ""
        extra += ", guided matching" if self.guided else ""
        extra += f", a finer octave under {FINE_OCTAVE_BELOW} px" if self.fine_octave else ""
        return (f"{self.max_features} SIFT features per photo, peak threshold "
                f"{self.peak_threshold:.4g}{extra}; {self.init_trials} initialisation trials, {self.init_inliers} / "
                f"{self.abs_pose_inliers} inliers for the first pair / each next photo")


LADDER: Tuple[Rung, ...] = (
    Rung("default"),
    Rung("denser SIFT", 16384, 0.004, True, init_trials=400, min_matches=10,
         init_inliers=50, abs_pose_inliers=15, fine_octave=True),
    Rung("densest SIFT", 32768, 0.002, True, init_trials=400, min_matches=10,
         init_inliers=50, abs_pose_inliers=15, fine_octave=True),
    Rung("weak overlap", 32768, 0.002, True, guided=True, init_trials=800, min_matches=6,
         init_inliers=25, abs_pose_inliers=10, fine_octave=True),
)


def options(rung: Rung, long_side: int = MAX_FEATURE_IMAGE_SIZE, seed: int = 0,
            threads: int = -1):
    """(extraction, matching, verification, mapping) pycolmap options of one rung, for
    photos whose longer side is long_side pixels (the mapper's errors are in the photos'
    pixels), with RANSAC's and the mapper's random choices drawn from seed, extraction
    and matching on threads threads (-1: all cores), the mapper on one.

    With the seed given and the photos numbered in name order (capture/sfm.py), a run
    on one thread is repeatable bit for bit: COLMAP's verification draws from an
    unseeded generator, and its extractor numbers photos as its threads finish them,
    so the same photos gave other poses each run (on blurred fern the worst camera
    moved over 1.56-2.75% of the spread in 30 runs). On more threads the poses still
    move a little: blurred fern's all-core run matched the one-thread run bit for bit
    here, and missed it by 0.24% of the spread on the CI machine and by 1% beside
    another heavy job, so only the one-thread run is bitwise (the cause
    inside pycolmap is not pinned down). The mapper's threads split its
    larger bundle adjustments, whose sums then vary: lego's 100 renders gave 5055 and
    5057 points in three runs on both cores, three identical runs on one, in the same
    45-48 s (docs/lab-notebook.md).
    """
    import pycolmap

    extract = pycolmap.FeatureExtractionOptions()
    extract.num_threads = threads
    extract.use_gpu = False
    extract.max_image_size = MAX_FEATURE_IMAGE_SIZE
    extract.sift.max_num_features = rung.max_features
    extract.sift.peak_threshold = rung.peak_threshold
    extract.sift.domain_size_pooling = rung.dsp_affine
    extract.sift.estimate_affine_shape = rung.dsp_affine
    if rung.fine_octave and long_side < FINE_OCTAVE_BELOW:
        # the pyramid starts at 4x; one more octave keeps its coarsest at COLMAP's
        extract.sift.first_octave = -2
        extract.sift.num_octaves = 5
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.guided_matching = rung.guided
    matching.num_threads = threads
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = seed
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = seed
    mapping.num_threads = 1
    mapping.mapper.num_threads = 1
    mapping.init_num_trials = rung.init_trials
    mapping.min_num_matches = rung.min_matches
    mapping.mapper.init_min_num_inliers = rung.init_inliers
    mapping.mapper.abs_pose_min_num_inliers = rung.abs_pose_inliers
    max_error = MAX_ERROR_PX * max(1.0, long_side / MAX_FEATURE_IMAGE_SIZE)
    mapping.mapper.filter_max_reproj_error = max_error
    mapping.triangulation.complete_max_reproj_error = max_error
    mapping.triangulation.merge_max_reproj_error = max_error
    return extract, matching, verify, mapping
