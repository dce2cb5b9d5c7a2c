"""Render experiments/peers/patches.py's patches of every held-out photo with a trained
nerfacto (run in nerfstudio's virtualenv by nerfacto.sh):

    python nerfacto_patches.py <run's config.yml> <out.npz>

Writes rgb [views, PATCHES, SIZE, SIZE, 3] float32, the photos' file names and the
checkpoint's step.
"""

import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import patches  # noqa: E402
from nerfstudio.utils.eval_utils import eval_setup  # noqa: E402


def main(config: str, out: str) -> None:
    # nerfstudio 1.1.5 loads its own checkpoints with torch.load's old default; torch >=
    # 2.6 defaults to weights_only=True, which refuses the numpy scalars it saved
    load = torch.load
    torch.load = lambda *a, **k: load(*a, **{**k, "weights_only": False})
    _, pipeline, _, step = eval_setup(Path(config), test_mode="test")
    dataset = pipeline.datamanager.eval_dataset
    cams = dataset.cameras
    rgb = []
    for pos in range(len(dataset)):
        h, w = int(cams.height[pos]), int(cams.width[pos])
        coords = torch.from_numpy(patches.pixel_centres(pos, h, w)).float()
        views = []
        for k in range(patches.PATCHES):
            bundle = cams.generate_rays(camera_indices=pos, coords=coords[k])
            with torch.no_grad():
                views.append(pipeline.model.get_outputs_for_camera_ray_bundle(bundle)["rgb"]
                             .cpu().numpy())
        rgb.append(np.stack(views))
        print(f"view {pos + 1}/{len(dataset)}", flush=True)
    np.savez(out, rgb=np.stack(rgb).astype(np.float32), step=step,
             names=np.array([os.path.basename(str(p)) for p in dataset.image_filenames]))


if __name__ == "__main__":
    main(*sys.argv[1:3])
