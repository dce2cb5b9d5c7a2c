"""Our run scored on the held-out patches that experiments/peers/patches.py picks (four
64x64 patches of every held-out photo), for capture_peer.py and capture_ab.py."""

from __future__ import annotations

import numpy as np

from experiments.peers import patches


def our_patches(run_dir: str) -> tuple:
    """(predicted, photo) patches [views, PATCHES, SIZE, SIZE, 3] of our run's held-out
    photos, rendered through the capture's lens at the patches' pixel centres."""
    import tensorflow as tf

    from cheaper_nerf_tf.rendering import rays
    from cheaper_nerf_tf.training.run import load_run
    from experiments.bench.configs import config_of_run

    run = load_run(config_of_run(run_dir), log=lambda s: None)
    s, render = run.scene, run.make_chunk_renderer()
    table = s.directions()
    table = None if table is None else tf.constant(table.reshape(-1, 3))
    preds, photos = [], []
    for pos, i in enumerate(s.splits["test"]):
        centres = patches.pixel_centres(pos, s.height, s.width).reshape(-1, 2)
        row, col = (centres[:, 0] - 0.5).astype(np.int64), (centres[:, 1] - 0.5).astype(np.int64)
        pose = tf.constant(np.broadcast_to(s.poses[i][:3, :4], (len(row), 3, 4)), tf.float32)
        o, d = rays.rays_from_pixels(col, row, pose, s.height, s.width, s.focal, table)
        rgb = np.concatenate([render(o[k:k + 4096], d[k:k + 4096],
                                     tf.math.l2_normalize(d[k:k + 4096], -1)).rgb.numpy()
                              for k in range(0, len(row), 4096)])
        preds.append(rgb.reshape(patches.PATCHES, patches.SIZE, patches.SIZE, 3))
        photos.append(patches.crop(np.asarray(s.images[i], np.float32), pos))
    return np.stack(preds), np.stack(photos)


def patch_scores(pred: np.ndarray, photo: np.ndarray) -> dict:
    """PSNR (each view's patches as one image, then the mean over views), SSIM and LPIPS
    (Alex) of each patch, averaged."""
    from cheaper_nerf_tf.evaluation import metrics

    pred = np.clip(pred, 0.0, 1.0)
    per_view = [metrics.psnr(p.reshape(-1, p.shape[-2], 3), t.reshape(-1, t.shape[-2], 3))
                for p, t in zip(pred, photo)]
    flat_p, flat_t = pred.reshape((-1,) + pred.shape[2:]), photo.reshape((-1,) + photo.shape[2:])
    return {"psnr": float(np.mean(per_view)), "psnr_per_view": [float(v) for v in per_view],
            "ssim": float(np.mean([metrics.ssim(a, b) for a, b in zip(flat_p, flat_t)])),
            "lpips_alex": float(np.mean([metrics.lpips(a, b, "alex")
                                         for a, b in zip(flat_p, flat_t)]))}
