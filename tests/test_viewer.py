"""The browser viewer: camera conventions, one renderer with make render, faults, and a
real headless Chromium (Debian's chromium, driven by playwright) looking at a run."""

import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from cheaper_nerf_tf.config import Config, DataConfig, ModelConfig, RenderConfig, TrainConfig
from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.rendering import rays
from cheaper_nerf_tf.rendering.images import to_uint8
from conftest import ROOT

pytest.importorskip("viser")
from cheaper_nerf_tf.viewer import cameras  # noqa: E402
from cheaper_nerf_tf.viewer.server import Viewer  # noqa: E402

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def tiny_config(data_dir, run_dir, steps=300):
    return Config(data=DataConfig(scene="embedded", data_dir=data_dir, procedural_size=32),
                  model=ModelConfig(netdepth=2, netwidth=32, skips=(), multires=6,
                                    multires_views=2),
                  render=RenderConfig(method="cheaper_occ", n_samples=32, chunk=1024,
                                      occ_resolution=16, occ_warmup=50),
                  train=TrainConfig(run_dir=str(run_dir), batch_size=256, max_steps=steps,
                                    log_every=100, image_every=0, ckpt_every=0, lrate=5e-3))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A cheaper_occ run of the embedded scene at 32x32, 300 steps (about 10 s)."""
    from cheaper_nerf_tf.data import procedural
    from cheaper_nerf_tf.training.trainer import Trainer

    root = tmp_path_factory.mktemp("viewer")
    procedural.write_scene(str(root / "scene"), size=32, n_train=20, n_val=2, n_test=4)
    cfg = tiny_config(str(root / "scene"), root / "run")
    Trainer(cfg, log=lambda s: None).train()
    return cfg


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- cameras -----------------------------------------------------------------------------

def test_browser_camera_round_trips_and_looks_where_the_pose_looks():
    c2w = rays.orbit_pose(40.0, -30.0, 4.0)
    wxyz, pos = cameras.viewer_from_c2w(c2w)
    np.testing.assert_allclose(cameras.c2w_from_viewer(wxyz, pos), c2w, atol=1e-6)
    from viser.transforms import SO3

    cv = SO3(wxyz).as_matrix()  # OpenCV axes: +z forward, +y down
    np.testing.assert_allclose(cv[:, 2], -c2w[:3, 2], atol=1e-6)
    np.testing.assert_allclose(cv[:, 1], -c2w[:3, 1], atol=1e-6)
    cam = cameras.view_camera(cameras.fov_y(100, 138.9), 1.5, 100, type(
        "S", (), {"ndc": True, "height": 378, "width": 504, "focal": 407.6})())
    assert (cam.height, cam.width) == (100, 150) and cam.focal == pytest.approx(138.9)
    assert cam.ndc and cam.ndc_intrinsics == (378, 504, 407.6)  # training's NDC space


# --- one renderer --------------------------------------------------------------------------

def test_a_viewer_frame_is_make_renders_image_at_that_pose(trained):
    from cheaper_nerf_tf.training.run import load_run

    run = load_run(trained, log=lambda s: None)
    s = run.scene
    pose = s.render_poses[3]
    viewer = Viewer(run, full_height=s.height)
    wxyz, pos = cameras.viewer_from_c2w(pose)
    key = (tuple(wxyz), tuple(pos), cameras.fov_y(s.height, s.focal), s.width / s.height,
           "rgb")
    frame, info = viewer.render_frame(key, s.height, "rgb")
    reference = to_uint8(run.render_image(pose)["rgb"])  # what make render writes
    assert frame.shape == reference.shape == (32, 32, 3)
    assert np.abs(frame.astype(int) - reference).max() <= 1, info
    assert reference.std() > 5  # a scene, not a blank frame


# --- faults --------------------------------------------------------------------------------

def test_a_taken_port_is_one_line_naming_it_and_the_flag(trained):
    from cheaper_nerf_tf.training.run import load_run

    run = load_run(trained, log=lambda s: None)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(UserError, match=f"port {port} .*in use.*--viewer_port"):
            Viewer(run, "127.0.0.1", port).start()


@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_make_view_without_a_checkpoint_says_so_and_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cheaper_nerf_tf.cli.view",
                           f"--run_dir={tmp_path / 'none'}", "--procedural_size=16",
                           f"--data_dir={tmp_path / 'scene'}", f"--viewer_port={free_port()}"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no checkpoint" in errors[0] and "train first" in errors[0]


def test_rendering_beside_training_changes_nothing(tiny_embedded, tmp_path):
    """A viewer rendering from the live weights in another thread (as a connected
    browser makes it) leaves the trained weights bit-identical."""
    from cheaper_nerf_tf.training.trainer import Trainer

    def cfg(run):
        return tiny_config(tiny_embedded, tmp_path / run, steps=60).replace(
            data={"procedural_size": 16}, render={"occ_warmup": 20, "occ_update_every": 5})

    alone = Trainer(cfg("alone"), log=lambda s: None)
    alone.train()
    watched = Trainer(cfg("watched"), log=lambda s: None)
    viewer = Viewer(watched, full_height=16)
    stop, frames = threading.Event(), []
    pose = watched.scene.render_poses[0]
    wxyz, pos = cameras.viewer_from_c2w(pose)
    key = (tuple(wxyz), tuple(pos), 0.7, 1.0, "rgb")

    def browse():
        while not stop.is_set():
            frames.append(viewer.render_frame(key, 16, "rgb")[0])

    t = threading.Thread(target=browse)
    t.start()
    try:
        watched.train()
    finally:
        stop.set()
        t.join()
    assert len(frames) >= 2
    for a, b in zip(alone.trainable_variables, watched.trainable_variables):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    np.testing.assert_array_equal(alone.grid.occupied.numpy(), watched.grid.occupied.numpy())


# --- a real browser -------------------------------------------------------------------------

def wait_for(cond, timeout=120.0):
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            return False
        time.sleep(0.1)
    return True


def screenshot(page) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(float)


@pytest.mark.slow
def ticked(page) -> list:
    """The checked state of the page's overlay checkboxes, in order."""
    # viser's own settings are Mantine inputs (ids "mantine-..."); ours have the ids of
    # their handles
    return page.locator("input[type=checkbox]:not([id^=mantine])").evaluate_all(
        "els => els.map(e => e.checked)")


@pytest.mark.heavy
def test_headless_chromium_sees_the_scene_and_follows_the_mouse(trained, tmp_path):
    if not os.path.exists(CHROMIUM):
        pytest.skip("chromium is not installed (.ci/run installs it: apt-get install chromium)")
    sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright
    from PIL import Image

    from cheaper_nerf_tf.training.run import load_run

    run = load_run(trained, log=lambda s: None)
    port = free_port()
    viewer = Viewer(run, "127.0.0.1", port, full_height=96, log=lambda s: None).start()
    # a browser opens on the render alone: the overlays wait until asked
    assert not any(viewer.overlays.values())
    assert 16 <= viewer.preview_height <= 96

    def settled(n):
        return lambda: viewer.frames >= n and all(
            c.refined for c in viewer.clients.values()) and viewer.clients

    def quiet():  # settled, and no frame for a second (the browser's aspect has arrived)
        frames = viewer.frames
        time.sleep(1.0)
        return settled(1)() and viewer.frames == frames

    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
            page = browser.new_page(viewport={"width": 600, "height": 400})
            page.goto(f"http://127.0.0.1:{port}")
            assert wait_for(settled(1)), "no refined frame reached the browser"
            assert wait_for(quiet), "the frames do not settle"
            time.sleep(1.0)  # the image's upload to the canvas
            first = screenshot(page)
            assert ticked(page) == [False] * 3, "the overlays are on at open"
            state = next(iter(viewer.clients.values()))
            # it opened at the first training camera (nothing has moved it yet)
            opening = run.scene.poses[run.scene.splits["train"][0]]
            np.testing.assert_allclose(state.key[1], cameras.viewer_from_c2w(opening)[1],
                                       atol=1e-4)
            sent = state.frame
            n = viewer.frames
            page.mouse.move(200, 250)
            page.mouse.down()
            page.mouse.move(300, 260, steps=8)
            page.mouse.up()
            assert wait_for(lambda: viewer.frames >= n + 1 and settled(n + 1)()), \
                "no new frame after the drag"
            assert wait_for(quiet), "the frames do not settle after the drag"
            time.sleep(1.0)
            second = screenshot(page)
            for overlay in viewer.overlays:  # the cameras, box and grid back, for a picture
                viewer.show(overlay, True)
            assert wait_for(lambda: ticked(page) == [True] * 3, timeout=10), \
                f"the checkboxes do not follow the server: {ticked(page)}"
            time.sleep(1.0)
            page.screenshot(path=os.environ.get("CHEAPER_NERF_VIEWER_SHOT",
                                                str(tmp_path / "viewer.png")))
            # ten more clients at once, then gone mid-render: the server keeps serving
            extra = [browser.new_page(viewport={"width": 160, "height": 120})
                     for _ in range(10)]
            for e in extra:
                e.goto(f"http://127.0.0.1:{port}", wait_until="commit")
            wait_for(lambda: len(viewer.clients) >= 6, timeout=60)
            for e in extra:
                e.close()
            n = viewer.frames
            page.mouse.move(300, 250)
            page.mouse.down()
            page.mouse.move(220, 230, steps=8)
            page.mouse.up()
            assert wait_for(lambda: viewer.frames > n, timeout=60), "server stopped serving"
            browser.close()
    finally:
        viewer.stop()
    # the page shows the scene and follows the camera
    region = (slice(140, 380), slice(40, 380))  # clear of the notice and the control panel
    moved = np.abs(first[region] - second[region]).mean()
    assert moved > 3.0
    shown = np.asarray(Image.fromarray(sent).resize((600, 400), Image.BILINEAR), float)
    diff = np.abs(first[region] - shown[region]).mean()
    assert diff < 12.0, f"the page differs from the server's frame by {diff:.1f} levels"
    assert diff < 0.5 * moved, "the page is as far from its frame as from the next view"
    assert first[region].std() > 5.0
