"""Camera poses from a folder of photos (structure from motion with pycolmap), written in
the LLFF layout the loader reads.

    photos/ -> SIFT features -> matches (exhaustive up to 100 images, sequential beyond)
            -> incremental mapping, one shared camera -> <out>/poses_bounds.npy,
               <out>/images/ (the registered photos), <out>/images_<factor>/

poses_bounds.npy follows LLFF's imgs2poses: per registered image a 3x5 matrix, camera to
world with rotation columns [down, right, back] and a column [H, W, focal] of the
photos' full size, then the near and far depth bounds: the 0.1 and 99.9 percentiles of
the depths of the sparse points that image sees (those seen in 3 or more photos, unlike
imgs2poses, which also takes the noisier two-view points). Photos that did not register
are listed and left out. Until 90% register, the rungs of capture/ladder.py are tried in
turn (denser features, then matching and mapping that tolerate weak overlap), keeping
the best model; below a floor (half the photos, at least 8) nothing is written.
Every random choice is seeded and the photos are numbered in name order, so the same
photos give the same poses bit for bit on one thread, and within about 1% of the camera
spread on all cores (capture/ladder.py's options say why). Each rung logs the
keypoints' noise (capture/noise.py); photos that read as blurred have their features
found again on sharpened copies (capture/features.py).

Everything is built in a temporary folder beside OUT and renamed into place at the end,
so a failure leaves nothing half-written in OUT.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from cheaper_nerf_tf.capture import features, ladder
from cheaper_nerf_tf.data.colmap import world_to_camera
from cheaper_nerf_tf.errors import DataError, UserError, first_line

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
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
    # the folder the registered photos are read from (the photos turned upright, in the
    # work folder, when they carried an EXIF rotation)
    source: str = ""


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


def _reconstruct(folder: str, names: Sequence[str], work: str, rung: ladder.Rung,
                 camera_model: str, log: Callable[[str], None], long_side: int, seed: int,
                 threads: int, features_from: str):
    """One rung: (the largest reconstruction or None, the folder the features were
    found in: features_from, or the photos sharpened when their keypoints read as
    blurred there)."""
    import pycolmap

    db = os.path.join(work, "database.db")
    sparse = os.path.join(work, "sparse")
    shutil.rmtree(sparse, ignore_errors=True)
    os.makedirs(sparse)
    extract, matching, verify, mapping = ladder.options(rung, long_side, seed, threads)
    args = (camera_model, long_side, extract, matching, verify)
    sigma, used = features.match_photos(db, features_from, names, *args)
    log(f"  keypoint noise {sigma:.2f} px, from {used} verified matches (fern's sharp "
        "photos read 0.30-0.38, blurred ones 0.7)")
    if sigma > features.BLURRED_SIGMA_PX and features_from == folder:
        features_from = features.sharpen_photos(folder, names, os.path.join(work, "sharpened"),
                                                long_side)
        sigma, used = features.match_photos(db, features_from, names, *args)
        log(f"  the photos read as blurred (over {features.BLURRED_SIGMA_PX} px): features "
            f"found again on them through an unsharp mask, keypoint noise {sigma:.2f} px "
            f"from {used} matches")
    recs = pycolmap.incremental_mapping(db, folder, sparse, options=mapping)
    if not recs:
        return None, features_from
    if len(recs) > 1:
        sizes = sorted((r.num_reg_images() for r in recs.values()), reverse=True)
        log(f"  pycolmap made {len(recs)} separate models ({', '.join(map(str, sizes))} "
            "photos): using the largest (they share too few matches to be joined)")
    return max(recs.values(), key=lambda r: r.num_reg_images()), features_from


def default_floor(n: int) -> int:
    """The fewest registered photos a scene is written from: half, and at least 8 (all of
    them when there are fewer)."""
    return min(n, max(8, -(-n // 2)))


def run_sfm(folder: str, *, camera_model: str = "SIMPLE_RADIAL",
            log: Callable[[str], None] = print, work_dir: Optional[str] = None,
            min_registered: int = -1, rungs: Sequence[ladder.Rung] = ladder.LADDER,
            seed: int = 0, threads: int = -1) -> SfMResult:
    """Structure from motion on the photos in folder (see the module docstring): the
    rungs of the ladder in turn until 90% register, keeping the best model; a DataError
    when the best is below min_registered (-1: default_floor). seed: RANSAC's and the
    mapper's; threads: extraction's and matching's (-1: all cores); on one thread the
    same photos and seed give the same poses bit for bit (see ladder.options). The
    result's source is
    where the registered photos are read from: photos with an EXIF rotation are turned
    upright into work_dir (give one to keep them; a temporary one is removed)."""
    try:
        import pycolmap
    except ImportError:
        raise UserError("pycolmap is not installed: run make install (it is in setup.cfg)") \
            from None
    names = list_images(folder)
    floor = default_floor(len(names)) if min_registered < 0 else min_registered
    # COLMAP's own progress is hundreds of INFO lines; the summary lines below say what
    # happened, and its warnings and errors still show
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.WARNING)
    t0 = time.perf_counter()
    attempts = []
    own = work_dir is None
    work = work_dir or tempfile.mkdtemp(prefix="sfm-")
    try:
        folder = upright_photos(folder, names, os.path.join(work, "upright"), log)
        height, width = check_images(folder, names)
        best, best_n = None, 0
        features_from = folder  # the sharpened photos, once they read as blurred
        for rung in rungs:
            t_rung = time.perf_counter()
            try:
                rec, features_from = _reconstruct(folder, names, work, rung, camera_model,
                                                  log, max(height, width), seed, threads,
                                                  features_from)
            except Exception as e:  # COLMAP reports failures through several types
                rec = None
                attempts.append(f"{rung.name}: failed ({first_line(e)})")
                log(f"structure from motion, rung {attempts[-1]}")
                continue
            n = 0 if rec is None else rec.num_reg_images()
            attempts.append(f"{rung.name}: {n} of {len(names)}")
            log(f"structure from motion, rung {rung.name} ({rung.describe()}): {n} of "
                f"{len(names)} registered in {time.perf_counter() - t_rung:.0f} s")
            if n > best_n:
                # the result is read now: the next rung overwrites the work folder
                best_n = n
                best = _result(rec, names, height, width, 0.0, attempts) if n >= 3 else None
            if n >= MIN_REGISTERED_FRACTION * len(names):
                break
        seconds = time.perf_counter() - t0
        log(f"structure from motion: {best_n} of {len(names)} registered, {len(attempts)} "
            f"rung(s), {seconds:.0f} s in all")
        if best is None or best_n < max(floor, 3):
            raise DataError(f"structure from motion registered {best_n} of {len(names)} "
                            f"photos in {folder} (rungs: {'; '.join(attempts)}), below the "
                            f"floor of {max(floor, 3)} (--min_registered): nothing written; "
                            "take photos with more overlap between neighbours, of more "
                            "texture, or at a larger size")
        best.seconds, best.attempts = seconds, attempts
        best.source = folder
        return best
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


def upright_photos(folder: str, names: Sequence[str], out: str,
                   log: Callable[[str], None]) -> str:
    """folder itself, or (when a photo carries an EXIF rotation, as phone photos do) out
    holding every photo turned upright: COLMAP reads the pixels as stored."""
    from PIL import Image, ImageOps

    rotated = []
    for name in names:
        try:
            with Image.open(os.path.join(folder, name)) as im:
                if im.getexif().get(0x0112, 1) not in (1, None):  # 0x0112: Orientation
                    rotated.append(name)
        except Exception:  # unreadable: check_images names it
            return folder
    if not rotated:
        return folder
    log(f"{len(rotated)} of {len(names)} photos carry an EXIF rotation: turning them upright")
    os.makedirs(out, exist_ok=True)
    for name in names:
        with Image.open(os.path.join(folder, name)) as im:
            up = ImageOps.exif_transpose(im)
            jpeg = name.lower().endswith((".jpg", ".jpeg"))
            up.save(os.path.join(out, name), **({"quality": 95} if jpeg else {}))
    return out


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
        w2c = world_to_camera(img)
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
        kind, why = write_scene_flags(res, tmp, factor)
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
            "downscaled": os.path.join(out, f"images_{factor}") if factor > 1 else "",
            "kind": kind, "why": why}


SCENE_FLAGS = "scene.flags"


def write_scene_flags(res: SfMResult, out: str, factor: int) -> Tuple[str, str]:
    """<out>/scene.flags: the scene kind the cameras show (data/scene_kind.py) and the
    image folder written, which make train reads after the scene's own flagfile.
    Returns (kind, why)."""
    from cheaper_nerf_tf.data import scene_kind

    opengl = res.c2w.copy()
    opengl[:, :3, 1:3] *= -1.0  # OpenCV's y down, z forward -> OpenGL's y up, z back
    kind, why = scene_kind.classify(opengl)
    lines = ["# written by make poses (cheaper_nerf_tf/capture/sfm.py); make train reads it",
             f"# the cameras: {why}", f"--scene_kind={kind}", f"--llff_factor={factor}"]
    with open(os.path.join(out, SCENE_FLAGS), "w") as f:
        f.write("\n".join(lines) + "\n")
    return kind, why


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
