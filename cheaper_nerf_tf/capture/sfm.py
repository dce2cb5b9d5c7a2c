"""Camera poses from a folder of photos (structure from motion with pycolmap), written in
the LLFF layout the loader reads.

    photos/ -> SIFT features -> matches (exhaustive up to 100 images, sequential beyond)
            -> incremental mapping, one shared camera -> <out>/poses_bounds.npy,
               <out>/images/ (the registered photos), <out>/images_<factor>/

poses_bounds.npy follows LLFF's imgs2poses: per registered image a 3x5 matrix, camera to
world with rotation columns [down, right, back] and a column [H, W, focal] of the
photos' full size, then the near and far depth bounds: the 0.1 and 99.9 percentiles of
the depths of the sparse points that image sees (those seen in 3 or more photos, unlike
imgs2poses, which also takes the noisier two-view points). Photos that did not register are listed
and left out. When too few register, one retry uses denser features (more of them, a
lower peak threshold, domain-size pooling, affine shapes) and more initialisation trials.

Everything is built in a temporary folder beside OUT and renamed into place at the end,
so a failure leaves nothing half-written in OUT.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
import time
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from cheaper_nerf_tf.errors import DataError, UserError, first_line

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
EXHAUSTIVE_MAX = 100  # images; sequential matching beyond (a video-like capture)
MIN_REGISTERED_FRACTION = 0.9


@dataclasses.dataclass
class SfMResult:
    """What a run of structure from motion gave.

    names: registered image file names, in file order; c2w [N, 4, 4] OpenCV-convention
    camera-to-world (x right, y down, z forward); bounds [N, 2] near/far depths;
    height, width, focal: the photos' size and the shared focal length in pixels;
    unregistered: file names left out; reprojection_error: mean, in pixels;
    seconds: wall time; attempts: a description of each attempt.
    """

    names: List[str]
    c2w: np.ndarray
    bounds: np.ndarray
    height: int
    width: int
    focal: float
    unregistered: List[str]
    reprojection_error: float
    num_points: int
    seconds: float
    attempts: List[str]


def list_images(folder: str) -> List[str]:
    if not os.path.isdir(folder):
        raise DataError(f"photo folder not found: {folder} (give IMAGES=<folder of photos>)")
    names = sorted(f for f in os.listdir(folder) if f.lower().endswith(IMAGE_EXTS)
                   and not f.startswith("."))
    if len(names) < 3:
        raise DataError(f"{folder} has {len(names)} photos (.png/.jpg); structure from motion "
                        "needs at least 3 overlapping photos of the scene")
    return names


def check_images(folder: str, names: Sequence[str]):
    """Read every photo once: the common (height, width), or a DataError naming the file
    that is unreadable or of another size."""
    from PIL import Image

    size, first = None, None
    for name in names:
        path = os.path.join(folder, name)
        try:
            with Image.open(path) as im:
                im.load()
                wh = im.size
        except Exception as e:  # PIL raises many types for broken files
            raise DataError(f"cannot read photo {path} ({first_line(e)}): remove or "
                            "replace it") from None
        if size is None:
            size, first = wh, name
        elif wh != size:
            raise DataError(f"{name} is {wh[0]}x{wh[1]} but {first} is {size[0]}x{size[1]}: "
                            "all photos must share one size (one camera); resize them or "
                            "split the folder")
    return size[1], size[0]


def _options(dense: bool):
    import pycolmap

    extract = pycolmap.FeatureExtractionOptions()
    extract.use_gpu = False
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = 0
    if dense:
        extract.sift.max_num_features = 16384
        extract.sift.peak_threshold = 0.004  # default 0.0067: more features on low texture
        extract.sift.domain_size_pooling = True
        extract.sift.estimate_affine_shape = True
        mapping.init_num_trials = 400
        mapping.min_num_matches = 10
        mapping.mapper.init_min_num_inliers = 50
        mapping.mapper.abs_pose_min_num_inliers = 15
    return extract, mapping


def _reconstruct(folder: str, names: Sequence[str], work: str, dense: bool,
                 camera_model: str):
    """One attempt: the largest reconstruction (or None) of the photos."""
    import pycolmap

    db = os.path.join(work, "database.db")
    if os.path.exists(db):
        os.remove(db)
    sparse = os.path.join(work, "sparse")
    shutil.rmtree(sparse, ignore_errors=True)
    os.makedirs(sparse)
    extract, mapping = _options(dense)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    pycolmap.extract_features(db, folder, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extract, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    if len(names) <= EXHAUSTIVE_MAX:
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_sequential(db, matching_options=matching, device=pycolmap.Device.cpu)
    recs = pycolmap.incremental_mapping(db, folder, sparse, options=mapping)
    if not recs:
        return None
    return max(recs.values(), key=lambda r: r.num_reg_images())


def _pose(image) -> np.ndarray:
    """[4, 4] world-to-camera of a pycolmap Image (cam_from_world is a method in newer
    releases, an attribute in older ones)."""
    rigid = image.cam_from_world
    rigid = rigid() if callable(rigid) else rigid
    m = np.eye(4)
    m[:3, :4] = np.asarray(rigid.matrix())
    return m


def run_sfm(folder: str, *, camera_model: str = "SIMPLE_RADIAL",
            log: Callable[[str], None] = print, work_dir: Optional[str] = None) -> SfMResult:
    """Structure from motion on the photos in folder (see the module docstring)."""
    try:
        import pycolmap
    except ImportError:
        raise UserError("pycolmap is not installed: run make install (it is in setup.cfg)") \
            from None
    names = list_images(folder)
    height, width = check_images(folder, names)
    # COLMAP's own progress is hundreds of INFO lines; the summary lines below say what
    # happened, and its warnings and errors still show
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.WARNING)
    t0 = time.perf_counter()
    attempts = []
    own = work_dir is None
    work = work_dir or tempfile.mkdtemp(prefix="sfm-")
    try:
        rec = None
        for dense in (False, True):
            try:
                rec = _reconstruct(folder, names, work, dense, camera_model)
            except Exception as e:  # COLMAP reports failures through several types
                rec = None
                attempts.append(f"{'dense' if dense else 'default'} features: failed "
                                f"({first_line(e)})")
                continue
            n = 0 if rec is None else rec.num_reg_images()
            attempts.append(f"{'dense' if dense else 'default'} features: {n} of "
                            f"{len(names)} registered")
            log(f"structure from motion, {attempts[-1]}")
            if n >= MIN_REGISTERED_FRACTION * len(names):
                break
            if not dense:
                log("fewer than 90% registered: retrying with denser SIFT features (16384 "
                    "per image, peak threshold 0.004, domain-size pooling, affine shapes) and "
                    "400 initialisation trials")
        if rec is None or rec.num_reg_images() < 3:
            raise DataError(f"structure from motion registered "
                            f"{0 if rec is None else rec.num_reg_images()} of {len(names)} "
                            f"photos in {folder} ({'; '.join(attempts)}): the photos share too "
                            "few features; take more, overlapping photos of a textured scene")
        return _result(rec, names, height, width, time.perf_counter() - t0, attempts)
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


def _result(rec, names, height, width, seconds, attempts) -> SfMResult:
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    registered = [n for n in names if n in by_name]
    cams = {rec.image(i).camera_id for i in rec.reg_image_ids()}
    camera = rec.camera(next(iter(cams)))
    focal = float(camera.mean_focal_length())
    # depth bounds from points seen in 3 or more photos: two-view points are the worst
    # triangulated (on fern they put the nearest bound 30% too close); all points where
    # too few have longer tracks
    points = {pid: np.asarray(p.xyz) for pid, p in rec.points3D.items()
              if p.track.length() >= 3}
    if len(points) < 100:
        points = {pid: np.asarray(p.xyz) for pid, p in rec.points3D.items()}
    c2w, bounds = [], []
    for name in registered:
        img = by_name[name]
        w2c = _pose(img)
        c2w.append(np.linalg.inv(w2c))
        ids = [p.point3D_id for p in img.points2D
               if p.has_point3D() and p.point3D_id in points]
        xyz = np.stack([points[i] for i in ids]) if ids else np.zeros((0, 3))
        depth = (xyz @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
        depth = depth[depth > 0]
        if len(depth) < 2:
            raise DataError(f"photo {name} registered but sees {len(depth)} sparse points in "
                            "front of it: no depth bounds; take more overlapping photos")
        bounds.append([np.percentile(depth, 0.1), np.percentile(depth, 99.9)])
    return SfMResult(names=registered, c2w=np.stack(c2w), bounds=np.asarray(bounds),
                     height=height, width=width, focal=focal,
                     unregistered=[n for n in names if n not in by_name],
                     reprojection_error=float(rec.compute_mean_reprojection_error()),
                     num_points=rec.num_points3D(), seconds=seconds, attempts=attempts)


def llff_poses_bounds(res: SfMResult) -> np.ndarray:
    """[N, 17] LLFF poses_bounds: rotation columns [down, right, back] (from OpenCV's
    [right, down, forward]), the centre, [H, W, focal], near, far."""
    c2w = res.c2w[:, :3, :4]
    llff = np.concatenate([c2w[:, :, 1:2], c2w[:, :, 0:1], -c2w[:, :, 2:3], c2w[:, :, 3:4]], 2)
    hwf = np.broadcast_to(np.array([res.height, res.width, res.focal], np.float64)[:, None],
                          (len(c2w), 3, 1))
    poses = np.concatenate([llff, hwf], 2)  # [N, 3, 5]
    return np.concatenate([poses.reshape(len(c2w), 15), res.bounds], 1)


def write_llff(res: SfMResult, folder: str, out: str, factor: int,
               log: Callable[[str], None] = print) -> Dict[str, str]:
    """Write OUT in the LLFF layout, atomically: a temporary sibling folder renamed to out.

    OUT must not exist yet (or be empty), so nothing of a user's is overwritten.
    """
    from PIL import Image

    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise UserError(f"{out} exists already: choose another OUT, or remove it first")
    parent = os.path.dirname(os.path.abspath(out)) or "."
    try:
        os.makedirs(parent, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.tmp-", dir=parent)
    except OSError as e:
        raise UserError(f"cannot write into {parent} ({e.strerror or e}): choose a writable "
                        "OUT") from None
    try:
        np.save(os.path.join(tmp, "poses_bounds.npy"), llff_poses_bounds(res))
        os.makedirs(os.path.join(tmp, "images"))
        small = os.path.join(tmp, f"images_{factor}") if factor > 1 else None
        if small:
            os.makedirs(small)
        size = (max(1, res.width // factor), max(1, res.height // factor))
        for name in res.names:
            src = os.path.join(folder, name)
            shutil.copy2(src, os.path.join(tmp, "images", name))
            if small:
                with Image.open(src) as im:
                    # box filter = an area average, as the LLFF copies were made
                    im.convert("RGB").resize(size, Image.BOX).save(
                        os.path.join(small, os.path.splitext(name)[0] + ".png"))
        if os.path.isdir(out):
            os.rmdir(out)  # empty, checked above
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"out": out, "images": os.path.join(out, "images"),
            "downscaled": os.path.join(out, f"images_{factor}") if factor > 1 else ""}


def umeyama(src: np.ndarray, dst: np.ndarray):
    """The similarity (scale s, rotation R [3, 3], translation t [3]) that best maps
    points src [N, 3] onto dst [N, 3] in least squares: dst ~ s R src + t (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rot = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / np.mean(np.sum(a * a, 1)))
    return scale, rot, mu_d - scale * rot @ mu_s


def llff_to_opencv(poses_bounds: np.ndarray) -> np.ndarray:
    """[N, 3, 4] OpenCV camera-to-world (columns right, down, forward, centre) from LLFF
    poses_bounds [N, 17] (columns down, right, back, centre, hwf)."""
    p = poses_bounds[:, :15].reshape(-1, 3, 5)
    return np.concatenate([p[:, :, 1:2], p[:, :, 0:1], -p[:, :, 2:3], p[:, :, 3:4]], 2)
