"""make render (cli/video.py): a trained run's camera path as PNG frames and mp4 videos."""
import subprocess
import sys

import imageio.v2 as imageio
import pytest

from conftest import ROOT


@pytest.mark.slow
@pytest.mark.heavy
def test_render_writes_frames_and_videos_of_the_scene_size(tmp_path):
    common = ["--flagfile=experiments/configs/embedded.flags", "--method=cheaper_occ",
              f"--data_dir={tmp_path / 'scene'}", "--procedural_size=16", "--netwidth=16",
              "--netdepth=2", f"--run_dir={tmp_path / 'run'}"]
    train = subprocess.run([sys.executable, "-m", "cheaper_nerf_tf.cli.train", *common,
                            "--batch_size=64", "--max_steps=2", "--image_every=0",
                            "--eval_max_images=1"],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert train.returncode == 0, train.stderr[-2000:]
    done = subprocess.run([sys.executable, "-m", "cheaper_nerf_tf.cli.video", *common,
                           "--render_frames=3", "--fps=5"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = tmp_path / "run" / "render_000002"
    assert "wrote 3 frames" in done.stdout + done.stderr
    for kind in ("rgb", "depth"):
        frames = sorted(out.glob(f"{kind}_*.png"))
        assert [f.name for f in frames] == [f"{kind}_{i:03d}.png" for i in range(3)]
        assert all(imageio.imread(f).shape[:2] == (16, 16) for f in frames)
        video = imageio.mimread(out / f"{kind}.mp4")
        assert len(video) == 3 and video[0].shape[:2] == (16, 16)
    # the rgb frames differ along the path (the camera moves)
    first, last = (imageio.imread(out / f"rgb_{i:03d}.png") for i in (0, 2))
    assert (first != last).any()


def test_make_render_runs_the_video_entry_point():
    done = subprocess.run(["make", "-n", "render"], capture_output=True, text=True, cwd=ROOT)
    assert "-m cheaper_nerf_tf.cli.video --flagfile=experiments/configs/embedded.flags" in (
        done.stdout), done.stdout
