"""Photos to poses (pycolmap): fern's published poses recovered, bad input refused with
one line and nothing written."""

import os
import shutil
import subprocess
import sys
import time

import imageio.v3 as iio
import numpy as np
import pytest

from cheaper_nerf_tf.capture import sfm
from cheaper_nerf_tf.errors import DataError
from conftest import FERN, ROOT, shared_scene

pytest.importorskip("pycolmap")


def noise_photos(folder, n=4, size=(96, 128), seed=0):
    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        iio.imwrite(os.path.join(folder, f"{i:02d}.png"),
                    (rng.random(size + (3,)) * 255).astype(np.uint8))
    return str(folder)


def test_fewer_than_three_photos_is_one_line(tmp_path):
    folder = noise_photos(tmp_path / "two", n=2)
    with pytest.raises(DataError, match="has 2 photos .* at least 3") as e:
        sfm.run_sfm(folder, log=lambda s: None)
    assert "\n" not in str(e.value)


def test_unreadable_and_mixed_size_photos_are_named(tmp_path):
    folder = noise_photos(tmp_path / "broken")
    with open(os.path.join(folder, "01.png"), "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(DataError, match="cannot read photo .*01.png"):
        sfm.run_sfm(folder, log=lambda s: None)
    mixed = noise_photos(tmp_path / "mixed")
    iio.imwrite(os.path.join(mixed, "02.png"), np.zeros((50, 60, 3), np.uint8))
    with pytest.raises(DataError, match="02.png is 60x50 but 00.png is 128x96"):
        sfm.run_sfm(mixed, log=lambda s: None)


@pytest.mark.slow
def test_photos_that_share_no_features_fail_with_one_line_and_write_nothing(tmp_path):
    folder = noise_photos(tmp_path / "noise")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cheaper_nerf_tf.cli.poses", f"--images={folder}",
           f"--out={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "registered" in errors[0] and "of 4 photos" in errors[0]
    # every rung of the ladder was tried, one line each, before giving up
    from cheaper_nerf_tf.capture.ladder import LADDER

    for rung in LADDER:
        assert f"rung {rung.name} (" in proc.stdout
    assert "below the floor" in errors[0] and "nothing written" in errors[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".out")]  # no temp folder


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]])
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 3.0])
    s, r, t = sfm.umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(r, rot) and np.allclose(t, [1, -2, 3])


def _rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def test_pose_errors_align_orientations_and_find_the_one_bad_camera():
    from experiments.capture_ladder import pose_errors, relative_rotation_errors

    rng = np.random.default_rng(0)
    # a forward-facing rig: centres near the plane z = 0, looking along +z
    n = 12
    ref = np.zeros((n, 3, 4))
    for i in range(n):
        ref[i, :, :3] = _rotation(rng.normal(size=3), rng.uniform(0, 10))
        ref[i, :, 3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.normal(scale=0.01)]
    # ours: the same cameras in another frame (scale 0.3, a rotation, a shift)
    rot, scale, shift = _rotation([1, 2, 3], 40), 0.3, np.array([5.0, -1.0, 2.0])
    ours = np.zeros_like(ref)
    ours[:, :, :3] = rot.T @ ref[:, :, :3]
    ours[:, :, 3] = (ref[:, :, 3] - shift) @ rot / scale
    centre, rotation = pose_errors(ours, ref)
    assert centre.max() < 1e-9 and rotation.max() < 1e-5
    assert relative_rotation_errors(ours, ref).max() < 1e-5
    # one camera turned by 3 degrees: it, and only it, is off by about that much
    ours[4, :, :3] = ours[4, :, :3] @ _rotation([0, 1, 0], 3.0)
    centre, rotation = pose_errors(ours, ref)
    assert rotation[4] == pytest.approx(3.0, abs=0.4) and np.delete(rotation, 4).max() < 0.4
    relative = relative_rotation_errors(ours, ref)
    assert relative.max() == pytest.approx(3.0, abs=1e-4) and np.median(relative) < 1e-4


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_fern_poses_match_the_published_ones(tmp_path):
    """20 photos, no poses given: about 30 s of SfM on 2 cores (25.7 s measured)."""
    fern = shared_scene(FERN)
    photos = os.path.join(fern, "images_8")
    t0 = time.perf_counter()
    res = sfm.run_sfm(photos, log=lambda s: None)
    seconds = time.perf_counter() - t0
    assert len(res.names) >= 18 and res.reprojection_error < 1.5
    names = sorted(os.listdir(photos))
    published = np.load(os.path.join(fern, "poses_bounds.npy"))[
        [names.index(n) for n in res.names]]
    ours = sfm.llff_to_opencv(sfm.llff_poses_bounds(res))
    ref = sfm.llff_to_opencv(published)
    s, rot, t = sfm.umeyama(ours[:, :, 3], ref[:, :, 3])
    centres = s * ours[:, :, 3] @ rot.T + t
    # the spread: the largest distance of a camera from the cameras' centroid
    spread = np.max(np.linalg.norm(ref[:, :, 3] - ref[:, :, 3].mean(0), axis=-1))
    centre_err = np.linalg.norm(centres - ref[:, :, 3], axis=-1) / spread
    cos = [(np.trace(b[:, :3].T @ rot @ a[:, :3]) - 1) / 2 for a, b in zip(ours, ref)]
    rot_err = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    print(f"fern SfM: {len(res.names)}/20 registered in {seconds:.1f} s, centre error max "
          f"{centre_err.max():.4f} mean {centre_err.mean():.4f} of the spread, rotation "
          f"error max {rot_err.max():.3f} deg, reprojection {res.reprojection_error:.3f} px")
    assert centre_err.max() < 0.02 and rot_err.max() < 2.0
    # bounds in the published scale: the nearest bound (it sets the loader's scale)
    # agrees; the farthest depends on a few far points (and is infinity in NDC anyway)
    near, far = res.bounds[:, 0].min() * s, res.bounds[:, 1].max() * s
    print(f"near {near:.2f} (published {published[:, 15].min():.2f}), far {far:.2f} "
          f"(published {published[:, 16].max():.2f})")
    assert near == pytest.approx(published[:, 15].min(), rel=0.15)
    assert far == pytest.approx(published[:, 16].max(), rel=0.5)

    # the written scene loads like fern and trains (make train SCENE=custom)
    out = tmp_path / "myfern"
    sfm.write_llff(res, photos, str(out), factor=4, log=lambda s: None)
    assert sorted(os.listdir(out)) == ["images", "images_4", "poses_bounds.npy", "scene.flags"]
    flags_text = open(out / "scene.flags").read()
    assert "--scene_kind=forward" in flags_text and "--llff_factor=4" in flags_text
    from cheaper_nerf_tf.cli.flags import config_from_flagfile
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg = config_from_flagfile("experiments/configs/custom.flags", [
        f"--flagfile={out / 'scene.flags'}", f"--data_dir={out}", "--max_steps=2",
        f"--run_dir={tmp_path / 'run'}",
        "--netdepth=2", "--netwidth=16", "--multires=4", "--batch_size=64", "--image_every=0"])
    trainer = Trainer(cfg, log=lambda s: None)
    assert trainer.scene.width == 126 and trainer.scene.ndc
    assert np.isfinite(trainer.train()["loss"])
    shutil.rmtree(out)


# --- the ladder, the floor, phone photos -------------------------------------------------

def test_the_floor_is_half_the_photos_and_at_least_eight():
    assert [sfm.default_floor(n) for n in (3, 7, 8, 16, 20, 34, 100)] == [3, 7, 8, 8, 10,
                                                                          17, 50]


def test_photos_with_an_exif_rotation_are_turned_upright(tmp_path):
    from PIL import Image

    folder = tmp_path / "phone"
    folder.mkdir()
    stored = (np.arange(6 * 4 * 3) % 251).astype(np.uint8).reshape(6, 4, 3)  # 4 wide, 6 tall
    exif = Image.Exif()
    exif[0x0112] = 6  # turn 90 degrees clockwise to display
    Image.fromarray(stored).save(folder / "a.png", exif=exif)
    Image.fromarray(stored).save(folder / "b.png")
    logs = []
    out = sfm.upright_photos(str(folder), ["a.png", "b.png"], str(tmp_path / "up"),
                             logs.append)
    assert out == str(tmp_path / "up") and "1 of 2 photos carry an EXIF rotation" in logs[0]
    a = np.asarray(Image.open(os.path.join(out, "a.png")))
    np.testing.assert_array_equal(a, np.rot90(stored, k=-1))  # clockwise
    np.testing.assert_array_equal(np.asarray(Image.open(os.path.join(out, "b.png"))), stored)
    plain = tmp_path / "plain"
    plain.mkdir()
    Image.fromarray(stored).save(plain / "c.png")
    assert sfm.upright_photos(str(plain), ["c.png"], str(tmp_path / "x"), logs.append) == \
        str(plain)


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_photos_that_do_not_register_are_named_and_the_rest_kept(tmp_path):
    """fern plus 4 photos of noise: 20 of 24 register (above the floor of 12, below 90%)."""
    fern = shared_scene(FERN)
    folder = tmp_path / "mixed"
    shutil.copytree(os.path.join(fern, "images_8"), folder)
    noise_photos(tmp_path / "noise", n=4, size=(378, 504))
    for name in os.listdir(tmp_path / "noise"):
        shutil.copy(tmp_path / "noise" / name, folder / f"zz_noise_{name}")
    from cheaper_nerf_tf.capture.ladder import LADDER

    logs = []
    res = sfm.run_sfm(str(folder), log=logs.append, rungs=LADDER[:1])
    assert len(res.names) == 20 and sorted(res.unregistered) == [
        f"zz_noise_{i:02d}.png" for i in range(4)]
    assert any("rung default" in line and "20 of 24 registered" in line for line in logs)
    with pytest.raises(DataError, match="registered 20 of 24 .*below the floor of 21"):
        sfm.run_sfm(str(folder), log=logs.append, rungs=LADDER[:1], min_registered=21)


def test_small_photos_get_a_finer_octave_above_the_default_rung():
    from cheaper_nerf_tf.capture.ladder import FINE_OCTAVE_BELOW, LADDER, options

    for rung in LADDER:
        small = options(rung, FINE_OCTAVE_BELOW - 1)[0].sift
        large = options(rung, FINE_OCTAVE_BELOW)[0].sift
        assert (large.first_octave, large.num_octaves) == (-1, 4)  # COLMAP's pyramid
        want = (-1, 4) if rung.name == "default" else (-2, 5)
        assert (small.first_octave, small.num_octaves) == want, rung.name


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.parametrize("name", ["lego360", "fern_every_3rd", "fern_blur"])
def test_harder_photo_sets_register_and_pose_close_to_the_reference(tmp_path, name):
    """Photo sets made from the shared data: fern with a third of its photos (wider
    baselines; its worst camera 0.88-0.95% of the spread over five seeds) and fern
    blurred (1.86-2.41% before its photos were sharpened for features, 0.82-1.22%
    after) within the issue's 2% and 2 degrees; lego_200's 100 training renders as a
    360-degree capture, whose worst camera is 0.70-0.93% over five seeds but moved over
    0.60-2.11% in unseeded runs (2.1-2.9% before small photos got the finer octave):
    another CPU's floating point can draw another of those, so it is held to its mean
    camera (0.25-0.29%, 0.46-0.49% before) and a worst camera under 3%."""
    from experiments import capture_ladder

    if not capture_ladder.available(name):
        pytest.skip(f"{name}'s source data is not in {capture_ladder.SHARED}")
    logs = []
    row = capture_ladder.run_set(name, str(tmp_path), log=logs.append)
    assert "refused" not in row, row
    # only the blurred set is sharpened (its keypoints read 0.70 px, the others' 0.32-0.36)
    assert any("read as blurred" in line for line in logs) == (name == "fern_blur"), logs
    assert row["registered"] >= 0.9 * row["photos"], row
    if name == "lego360":
        assert row["centre_error_mean"] < 0.004 and row["centre_error_max"] < 0.03, row
    else:
        assert row["centre_error_max"] < 0.02 and row["rotation_error_max_deg"] < 2.0, row


def test_runs_over_seeds_are_one_row_with_seed_0_and_the_spread():
    from experiments.capture_ladder import combine, markdown

    run = {"set": "s", "photos": 20, "seed": 0, "registered": 20, "rung": "default",
           "rungs_tried": 1, "seconds": 5.2, "centre_error_max": 0.0211,
           "centre_error_mean": 0.009, "rotation_error_max_deg": 0.7,
           "rotation_error_mean_deg": 0.3, "relative_rotation_error_max_deg": 1.0}
    better = dict(run, seed=1, centre_error_max=0.0189, seconds=6.4, centre_error_mean=0.5)
    refused = {"set": "s", "photos": 20, "seed": 2, "seconds": 3.0,
               "refused": "registered 4 of 20 ... below the floor of 10"}
    row = combine([run, better, refused])
    assert row["passed"] == 2 and len(row["runs"]) == 3  # refused below the floor counts
    line = markdown([row]).splitlines()[-1]
    # seed 0's errors and verdict, then the seeds' spread and count
    assert "| 3-6 | 2.11% / 0.90% | 0.70 / 0.30 deg | no | 1.89-2.11% / 0.70 deg | 2 of 3 |" \
        in line
    assert markdown([better]).splitlines()[-1].endswith("| yes | 1.89% / 0.70 deg | 1 of 1 |")
    assert "refused (below the floor)" in markdown([combine([refused])])


@pytest.mark.slow
# alone: beside the 800x800 drums test under make test-heavy's -n 2 the all-core poses
# moved by 1% of the spread, near the 1.5% this test allows them
@pytest.mark.heavy
@pytest.mark.alone
def test_a_run_is_repeatable_on_one_thread_and_close_on_all_cores_and_the_seed_draws_it(
        tmp_path):
    """Blurred fern, whose worst camera moved over 1.56-2.75% of the spread in 30 runs
    before the photos were numbered in name order and RANSAC seeded: the same poses bit
    for bit on one thread, within 1.5% of the spread on all cores (0.24% on the CI
    machine, docs/capture.md), other poses from another seed."""
    from experiments import capture_ladder

    if not capture_ladder.available("fern_blur"):
        pytest.skip(f"fern is not in {capture_ladder.SHARED}")
    folder, _ = capture_ladder.SETS["fern_blur"](str(tmp_path / "set"))

    def run(**kw):
        return sfm.run_sfm(folder, log=lambda s: None, rungs=sfm.ladder.LADDER[:1], **kw)

    one, again, every = run(threads=1), run(threads=1), run(threads=-1)
    assert again.names == one.names and len(one.names) == 20
    np.testing.assert_array_equal(again.c2w, one.c2w)
    assert again.focal == one.focal and again.num_points == one.num_points
    centres = one.c2w[:, :3, 3]
    spread = np.max(np.linalg.norm(centres - centres.mean(0), axis=-1))
    assert every.names == one.names
    assert np.max(np.linalg.norm(every.c2w[:, :3, 3] - centres, axis=-1)) < 0.015 * spread
    assert np.abs(run(seed=1, threads=1).c2w - one.c2w).max() > 1e-3


def test_a_negative_seed_is_refused_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cheaper_nerf_tf.cli.poses",
                           f"--images={tmp_path}", "--seed=-1"], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: --seed=-1 is out of range: it must lie in "
                                          "[0, 2147483647]")
    assert len(proc.stderr.strip().splitlines()) == 1
