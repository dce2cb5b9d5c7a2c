"""make poses on photo sets harder than fern, made from the data beside the project.

    python -m experiments.capture_ladder [--sets=fern_half,lego360,...] [--seeds=5] [--out=DIR]

Each set is written into a temporary folder (never committed) and run through
capture.sfm.run_sfm as make poses runs it; the recovered cameras are compared with the
set's reference poses after alignment (centre error as a fraction of the cameras'
spread after a similarity fitted on the centres, rotation error in degrees after a
rotation fitted on the orientations; see pose_errors). A set passes when at least 90% register
within 2% and 2 degrees, or when it is refused with the floor's one-line error.

A run of make poses is repeatable (its random choices are seeded, seed 0 by default),
but the seed is arbitrary, and on a hard set another draws poses of other accuracy (on
blurred fern the worst camera's centre error ranged over 1.56-2.75% in 30 unseeded
runs), so --seeds runs each set with seeds 0, 1, ...: the table gives seed 0's
verdict, the range over the seeds and how many passed.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from typing import Callable, Dict, List, Tuple

import numpy as np

from experiments.bench import commands

HERE = os.path.dirname(os.path.abspath(__file__))
SHARED = os.environ.get("CHEAPER_NERF_SHARED_DATA",
                        os.path.join(HERE, "..", "..", "shared", "data"))
FERN = os.path.join(SHARED, "nerf_llff_data", "fern")
LEGO_200 = os.path.join(SHARED, "nerf_synthetic", "lego_200")
PHONE_SIZE = (4032, 3024)  # width, height of a 12-megapixel phone photo


def _fern_reference() -> Tuple[list, np.ndarray]:
    from cheaper_nerf_tf.capture import sfm

    names = sorted(os.listdir(os.path.join(FERN, "images_8")))
    poses = np.load(os.path.join(FERN, "poses_bounds.npy"))
    return names, sfm.llff_to_opencv(poses)


def _fern_set(out: str, transform: Callable, keep=slice(None), ext=".png"):
    """fern's images_8 through transform(PIL image) -> PIL image; reference poses by name."""
    from PIL import Image

    names, ref = _fern_reference()
    os.makedirs(out, exist_ok=True)
    refs = {}
    for name, pose in list(zip(names, ref))[keep]:
        img = transform(Image.open(os.path.join(FERN, "images_8", name)).convert("RGB"))
        new = os.path.splitext(name)[0] + ext
        if isinstance(img, tuple):  # (image, save kwargs)
            img[0].save(os.path.join(out, new), **img[1])
        else:
            img.save(os.path.join(out, new))
        refs[new] = pose
    return out, refs


def _half(img):
    from PIL import Image

    return img.resize((img.width // 2, img.height // 2), Image.BOX)


def _blur(img):
    from PIL import ImageFilter

    return img.filter(ImageFilter.GaussianBlur(3))


def _low_contrast(img):
    a = np.asarray(img, np.float32)
    from PIL import Image

    return Image.fromarray(np.clip((a - a.mean()) * 0.25 + a.mean(), 0, 255).astype(np.uint8))


def _phone(img):
    """Upscaled to 4032x3024, stored turned a quarter (as a phone stores a portrait
    shot) with the EXIF orientation that turns it back, as JPEG."""
    from PIL import Image

    big = img.resize(PHONE_SIZE, Image.BICUBIC)
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 degrees clockwise to display
    # pixels stored so that a 90-degree clockwise turn gives the upright photo
    return big.transpose(Image.Transpose.ROTATE_90), {"quality": 92, "exif": exif}


def _lego360(out: str):
    """lego_200's 100 training renders over white: an inward-facing 360-degree capture."""
    from PIL import Image

    with open(os.path.join(LEGO_200, "transforms_train.json")) as f:
        frames = json.load(f)["frames"]
    os.makedirs(out, exist_ok=True)
    refs = {}
    for i, fr in enumerate(frames):
        rel = fr["file_path"] + ("" if fr["file_path"].endswith(".png") else ".png")
        rgba = np.asarray(Image.open(os.path.join(LEGO_200, rel)).convert("RGBA"), np.float32)
        rgb = rgba[..., :3] * rgba[..., 3:] / 255 + 255 * (1 - rgba[..., 3:] / 255)
        name = f"{i:03d}.png"
        Image.fromarray(np.clip(rgb + 0.5, 0, 255).astype(np.uint8)).save(
            os.path.join(out, name))
        c2w = np.asarray(fr["transform_matrix"], np.float64)[:3, :4].copy()
        c2w[:, 1:3] *= -1  # OpenGL (y up, looking along -z) -> OpenCV (y down, along +z)
        refs[name] = c2w
    return out, refs


SETS: Dict[str, Callable[[str], Tuple[str, dict]]] = {
    "fern": lambda d: _fern_set(d, lambda im: im),
    "fern_half": lambda d: _fern_set(d, _half),
    "fern_blur": lambda d: _fern_set(d, _blur),
    "fern_low_contrast": lambda d: _fern_set(d, _low_contrast),
    "fern_every_2nd": lambda d: _fern_set(d, lambda im: im, slice(None, None, 2)),
    "fern_every_3rd": lambda d: _fern_set(d, lambda im: im, slice(None, None, 3)),
    "fern_phone_exif": lambda d: _fern_set(d, _phone, ext=".jpg"),
    "lego360": _lego360,
}


def available(name: str) -> bool:
    return os.path.isdir(LEGO_200 if name == "lego360" else FERN)


def angle_deg(rot: np.ndarray) -> float:
    """The angle of a rotation matrix [3, 3], in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))))


def pose_errors(ours: np.ndarray, ref: np.ndarray):
    """Per camera: the centre error as a fraction of the spread (the largest distance of
    a reference camera from their centroid) after the similarity that best maps our
    centres onto the reference's, and the rotation error in degrees after the rotation
    that best maps our orientations onto the reference's (their chordal mean). Both
    [N, 3, 4] OpenCV camera-to-world.

    The rotation is fitted on the orientations because the centres' similarity leaves it
    ill-determined when the cameras lie near a plane, as a forward-facing capture's do:
    on fern at half size it tilted every camera by about 3 degrees that the relative
    rotations between cameras (free of any alignment) did not have.
    """
    from cheaper_nerf_tf.capture import sfm

    s, rot, t = sfm.umeyama(ours[:, :, 3], ref[:, :, 3])
    centres = s * ours[:, :, 3] @ rot.T + t
    spread = np.max(np.linalg.norm(ref[:, :, 3] - ref[:, :, 3].mean(0), axis=-1))
    centre = np.linalg.norm(centres - ref[:, :, 3], axis=-1) / spread
    u, _, vt = np.linalg.svd(sum(b[:, :3] @ a[:, :3].T for a, b in zip(ours, ref)))
    align = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    rotation = np.array([angle_deg(b[:, :3].T @ align @ a[:, :3]) for a, b in zip(ours, ref)])
    return centre, rotation


def relative_rotation_errors(ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Degrees between our and the reference's rotation from camera i to camera j, every
    pair i < j: no alignment involved."""
    n = len(ours)
    return np.array([angle_deg((ours[i][:, :3].T @ ours[j][:, :3]).T
                               @ (ref[i][:, :3].T @ ref[j][:, :3]))
                     for i in range(n) for j in range(i + 1, n)])


def run_set(name: str, root: str, log: Callable[[str], None] = lambda s: None,
            seed: int = 0) -> Dict:
    """Make the set under root, run make poses' SfM on it, measure; one result row."""
    from cheaper_nerf_tf.capture import sfm
    from cheaper_nerf_tf.errors import DataError

    folder, refs = SETS[name](os.path.join(root, name))
    row = {"set": name, "photos": len(refs), "seed": seed}
    lines = []

    def both(line):
        lines.append(line)
        log(line)

    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory(prefix="sfm-") as work:
            res = sfm.run_sfm(folder, log=both, work_dir=work, seed=seed)
    except DataError as e:
        row.update(refused=str(e), seconds=time.perf_counter() - t0,
                   rungs=[line for line in lines if "rung" in line])
        return row
    ours = sfm.llff_to_opencv(sfm.llff_poses_bounds(res))
    ref = np.stack([refs[n] for n in res.names])
    centre, rot = pose_errors(ours, ref)
    relative = relative_rotation_errors(ours, ref)
    row.update(registered=len(res.names), rung=res.attempts[-1].split(":")[0],
               rungs_tried=len(res.attempts), seconds=res.seconds,
               size=f"{res.width}x{res.height}", centre_error_max=float(centre.max()),
               centre_error_mean=float(centre.mean()),
               rotation_error_max_deg=float(rot.max()),
               rotation_error_mean_deg=float(rot.mean()),
               relative_rotation_error_max_deg=float(relative.max()),
               reprojection_px=res.reprojection_error)
    return row


def passes(row: Dict) -> bool:
    """The issue's bar: >= 90% registered within 2% and 2 degrees, or refused."""
    if "refused" in row:
        return "below the floor" in row["refused"]
    return (row["registered"] >= 0.9 * row["photos"] and row["centre_error_max"] < 0.02
            and row["rotation_error_max_deg"] < 2.0)


def combine(runs: List[Dict]) -> Dict:
    """One row from runs of a set with seeds 0, 1, ...: seed 0's fields (what make poses
    gives), each run's worst errors and seconds under "runs", and how many passed."""
    row = dict(runs[0])
    keys = ("seed", "registered", "rung", "seconds", "centre_error_max",
            "rotation_error_max_deg", "refused")
    row["runs"] = [{k: r[k] for k in keys if k in r} for r in runs]
    row["passed"] = sum(passes(r) for r in runs)
    return row


def _span(values, fmt: str) -> str:
    lo, hi = min(values), max(values)
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else \
        fmt.format(lo) + "-" + fmt.format(hi)


def markdown(rows) -> str:
    """The table: one row per set, seed 0's registered count, rung, errors and verdict
    (what make poses gives), then over all seeds run: the seconds, the worst camera's
    errors as ranges and how many seeds passed."""
    lines = ["| photo set | photos | registered | rung that succeeded (tried) | seconds | "
             "centre error (max / mean, of spread) | rotation error (max / mean) | "
             "within 2% and 2 deg | over the seeds: worst centre / rotation | seeds "
             "passing |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        runs = r.get("runs", [r])
        ok = [x for x in runs if "refused" not in x]
        secs = _span([x["seconds"] for x in runs], "{:.0f}")
        spread = "-" if not ok else (
            f"{_span([100 * x['centre_error_max'] for x in ok], '{:.2f}')}% / "
            f"{_span([x['rotation_error_max_deg'] for x in ok], '{:.2f}')} deg")
        passing = f"{r.get('passed', int(passes(r)))} of {len(runs)}"
        verdict = "yes" if passes(r) else "no"
        if "refused" in r:
            lines.append(f"| {r['set']} | {r['photos']} | refused (below the floor) | - | "
                         f"{secs} | - | - | {verdict} | {spread} | {passing} |")
            continue
        lines.append(f"| {r['set']} | {r['photos']} | {r['registered']} | {r['rung']} "
                     f"({r['rungs_tried']}) | {secs} | "
                     f"{100 * r['centre_error_max']:.2f}% / {100 * r['centre_error_mean']:.2f}% | "
                     f"{r['rotation_error_max_deg']:.2f} / {r['rotation_error_mean_deg']:.2f} deg | "
                     f"{verdict} | {spread} | {passing} |")
    return "\n".join(lines)


def main(argv) -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", default=",".join(SETS))
    p.add_argument("--seeds", type=int, default=1, help="runs of each set, seeds 0, 1, ...")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="photo-sets-") as root:
        for name in a.sets.split(","):
            if not available(name):
                print(f"{name}: its source data is not in {SHARED}; skipped")
                continue
            runs = []
            for seed in range(max(1, a.seeds)):
                runs.append(run_set(name, root, log=print, seed=seed))
                print(json.dumps(runs[-1]), flush=True)
            rows.append(combine(runs))
    md = markdown(rows)
    print(md)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        cmd = commands.command("experiments.capture_ladder", argv)
        commands.write_json(os.path.join(a.out, "capture.json"), {"command": cmd, "rows": rows})
        with open(os.path.join(a.out, "capture.md"), "w") as f:
            f.write(f"# make poses on harder photo sets\n\nCommand:\n\n    {cmd}\n\n{md}\n")


if __name__ == "__main__":
    main(sys.argv[1:])
