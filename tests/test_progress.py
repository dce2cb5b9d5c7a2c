"""Progress of long jobs: a line per item (or per `every`) with an ETA, and the up-front
cost line of an evaluation."""

import numpy as np

from cheaper_nerf_tf.progress import Eta, fmt_seconds


def test_eta_logs_every_nth_item_and_the_last_with_the_remaining_time():
    lines = []
    eta = Eta(5, "view", lines.append, every=2)
    for _ in range(5):
        eta.advance("ok")
    assert [line.split(":")[0] for line in lines] == ["view 2/5 (ok)", "view 4/5 (ok)",
                                                      "view 5/5 (ok)"]
    assert lines[-1].endswith("ETA 0m00s")
    assert fmt_seconds(3725) == "1h02m" and fmt_seconds(65) == "1m05s"
    assert fmt_seconds(float("nan")) == "?"


def test_evaluation_says_its_cost_first_and_one_line_per_view(tiny_embedded, tmp_path):
    from cheaper_nerf_tf.config import DataConfig
    from cheaper_nerf_tf.data import load_scene
    from cheaper_nerf_tf.evaluation import scoring

    scene = load_scene(DataConfig(scene="embedded", data_dir=tiny_embedded,
                                  procedural_size=16))

    def render(c2w):
        h, w = scene.height, scene.width
        return {"rgb": np.full((h, w, 3), 0.5, np.float32), "depth": np.zeros((h, w)),
                "mlp_points": h * w * 4, "composited": h * w * 2}

    lines = []
    res = scoring.evaluate(render, scene, str(tmp_path), 0, write=False, with_lpips=False,
                           log=lines.append, rays_per_second=256.0)
    n = res["num_images"]
    assert lines[0] == (f"rendering {n} test views at 16x16 ({n * 256} rays; at most about "
                        f"{fmt_seconds(n)} at training's 256 rays/s)")
    assert [line.split(" (")[0] for line in lines[1:]] == [f"test view {i + 1}/{n}"
                                                          for i in range(n)]
    assert "4 MLP points per ray" in lines[1]
