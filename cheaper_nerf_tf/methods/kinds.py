"""What a scene's kind decides (data/scene_kind.py): the settings a config leaves open
(None, 'auto') that depend on whether the scene is bounded, filled before the method's
own defaults (training/setup.py)."""

from __future__ import annotations

from typing import Callable

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.methods import base

Logger = Callable[[str], None]
OPEN = base.OPEN

# what a scene's kind decides where the config leaves it open (None, 'auto'). A 360
# scene lives in contracted space (fields/contraction.py), sampled piecewise out to
# far, never clipped to a box, with nerfacto's distortion weight, two proposal rounds
# (its far reaches need the second) and no density noise (a procedural 360 capture:
# with NeRF's noise of 1 its density collapsed onto the near plane), the field's
# gradients scaled within --near_scaling_reach (0.25) of a camera and a colour code per
# photo, and the density in the stretch each ray skips before its near bound penalised.
# Measured on the fruit capture, 5 minutes of one core each, on the held-out patches:
# --empty_near 0.01 26.88 dB against 25.23 without, the orbit's opacity before 0.3 from
# 0.26 to 0.06, 0.1 no better (experiments/results/fruit-empty-near-5m, -weight-5m);
# 23.28 dB without the scaling or the codes, 24.41 with the scaling, 23.73 with the
# codes (experiments/results/fruit-levers-5m); on the procedural 360 capture (300 steps) the
# scaling's reach decides: 25.02 without, 25.01 / 24.86 / 21.65 / 17.6 at 0.1 / 0.25 /
# 0.5 / 1 (its ball lies 0.75 from the cameras). A forward-facing one keeps the
# reference's LLFF noise.
UNBOUNDED = {"render": {"contraction": "linf", "spacing": "piecewise", "ray_clip": "none",
                        "near_scaling": True},
             "train": {"distortion": 0.002, "appearance": True, "empty_near": 0.01},
             "proposal": {"prop_samples": (128, 64)}, "model": {"raw_noise_std": 0.0}}
BOUNDED = {"render": {"contraction": "none", "spacing": "linear", "near_scaling": False},
           "train": {"distortion": 0.0, "appearance": False, "empty_near": 0.0},
           "proposal": {"prop_samples": (64,)}, "model": {"raw_noise_std": 0.0}}
FORWARD = {**BOUNDED, "model": {"raw_noise_std": 1.0}}
BY_KIND = {"360": UNBOUNDED, "forward": FORWARD, "object": BOUNDED}


def kind_defaults(cfg: Config, scene, log: Logger = print) -> Config:
    """cfg with the settings it leaves open filled from the scene's kind (BY_KIND), and a
    360 scene's rays never clipped to a box; a ConfigError where the method cannot model
    that kind."""
    table = BY_KIND.get(scene.kind, BOUNDED)
    if scene.kind == "360" and not base.get(cfg.render.method).unbounded:
        raise ConfigError(f"{scene.name} is a 360 scene (unbounded; scene kind from its "
                          f"cameras) and --method={cfg.render.method} models a bounded one: "
                          "use --method=cheaper_prop (contracted space), or "
                          "--scene_kind=object with --aabb=... for a box")
    out = {}
    for section, values in table.items():
        current = getattr(cfg, section)
        fill = {k: v for k, v in values.items() if getattr(current, k) in OPEN}
        if fill:
            out[section] = fill
    if scene.kind == "360":  # its room lies outside any box (--scene_kind=object clips)
        out.setdefault("render", {})["ray_clip"] = "none"
    return cfg.replace(**out)
