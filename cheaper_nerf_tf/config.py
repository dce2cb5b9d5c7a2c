"""One typed configuration, built once from flags at the entry point.

Library code takes these dataclasses (or plain arguments), never the parsed absl flags.
Defaults follow the NeRF TensorFlow reference implementation where it has one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Optional, Tuple

from cheaper_nerf_tf.errors import ConfigError

METHODS = ("vanilla", "cheaper", "cheaper_occ")
RAY_CLIPS = ("auto", "aabb", "none")
PRECISIONS = ("auto", "float32", "mixed_bfloat16", "mixed_float16")
DENSITY_ACTIVATIONS = ("relu", "softplus")
DATASET_TYPES = ("auto", "blender", "llff", "procedural")
STRATEGIES = ("default", "mirrored", "multi_worker")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    scene: str = "embedded"
    data_dir: str = ""  # empty: data/<layout>/<scene>, see datasets.default_data_dir
    dataset_type: str = "auto"
    white_bkgd: bool = True  # Blender only; LLFF scenes have no alpha
    downscale: int = 1  # Blender: area-average factor (2 = the original half_res)
    testskip: int = 1  # Blender: keep every testskip-th val/test frame
    llff_factor: int = 8  # LLFF: read images_<factor>/
    llffhold: int = 8  # LLFF: every llffhold-th image is held out for test
    spherify: bool = False  # LLFF: 360-degree captures
    ndc: bool = True  # LLFF: NDC rays for forward-facing scenes
    procedural_size: int = 64  # the embedded scene's image side in pixels


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    netdepth: int = 8
    netwidth: int = 256
    netdepth_fine: int = 0  # 0: the coarse network's depth
    netwidth_fine: int = 0  # 0: the coarse network's width
    skips: Tuple[int, ...] = (4,)
    multires: int = 10  # log2 of the max frequency for positions
    multires_views: int = 4  # the same for view directions
    use_viewdirs: bool = True
    density_activation: str = "relu"
    raw_noise_std: float = 0.0

    @property
    def fine_depth(self) -> int:
        return self.netdepth_fine or self.netdepth

    @property
    def fine_width(self) -> int:
        return self.netwidth_fine or self.netwidth


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    method: str = "vanilla"
    n_samples: int = 64
    n_importance: int = 0
    perturb: bool = True
    lindisp: bool = False
    chunk: int = 4096  # rays per forward pass when rendering whole images
    pool_factor: int = 4  # Cheaper-NeRF: k consecutive samples are averaged into one
    pool_coarse: bool = True
    pool_fine: bool = True
    mask_threshold: float = 0.0  # Cheaper-NeRF: keep samples with sigma > threshold
    # cheaper_occ: Cheaper-NeRF plus an occupancy grid that prunes samples before the MLP
    ray_clip: str = "auto"  # clip rays to the scene box: auto = for cheaper_occ only
    aabb: Tuple[float, ...] = ()  # the box, xmin,ymin,zmin,xmax,ymax,zmax; () = the scene's
    occ_resolution: int = 64  # cells per axis
    occ_threshold: float = 0.01  # a cell is empty when its opacity estimate is below this
    occ_decay: float = 0.95  # per-visit decay of a cell's estimate
    occ_warmup: int = 200  # steps before the first refresh (nothing is pruned before it)
    occ_update_every: int = 16  # steps between refreshes
    occ_update_fraction: float = 0.0625  # random cells per refresh (and as many occupied)
    # cheaper_occ, experimental: samples every render_step world units where the grid is
    # occupied (packed.py); -1: the box diagonal / 1024 (nerfacc's choice); 0 (default):
    # n_samples per ray, then pruned
    render_step: float = 0.0
    # cheaper_occ: MLP points per ray a training batch is kept within, by pooling more:
    # marching, at every step; with n_samples, until the grid's first refresh (the
    # warm-up, when nothing is pruned); -1: 16 when marching, none with n_samples (4 there
    # leads for the first ~2 minutes on lego_100 and then falls behind); 0: no bound
    points_per_ray: int = -1
    early_stop: float = 1e-4  # stop a ray where transmittance falls below this (0: off)
    # pieces a ray is marched in, checking transmittance between; 0: 4 when marching, 1
    # with n_samples (its pruned rays keep ~2 points: 4 small MLP calls cost more)
    march_segments: int = 0

    def stage_pool_factor(self, stage: str) -> int:
        """The pool factor of one stage ('coarse' or 'fine'); 1 for vanilla."""
        if self.method == "vanilla":
            return 1
        enabled = self.pool_coarse if stage == "coarse" else self.pool_fine
        return self.pool_factor if enabled else 1

    @property
    def use_mask(self) -> bool:
        return self.method in ("cheaper", "cheaper_occ")

    @property
    def use_grid(self) -> bool:
        return self.method == "cheaper_occ"

    def marches(self, aabb) -> bool:
        """Whether samples follow the grid (packed.march) instead of n_samples per ray."""
        return self.use_grid and self.render_step != 0 and aabb is not None

    def budget_per_ray(self, marching: bool) -> int:
        """--points_per_ray, or its default for the sampler (-1)."""
        return self.points_per_ray if self.points_per_ray >= 0 else (16 if marching else 0)

    def segments(self, marching: bool) -> int:
        """--march_segments, or its default for the sampler (0)."""
        return self.march_segments or (4 if marching else 1)

    @property
    def clips_rays(self) -> bool:
        return self.ray_clip == "aabb" or (self.ray_clip == "auto" and self.use_grid)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    run_dir: str = ""  # empty: runs/<scene>-<method>
    seed: int = 0
    batch_size: int = 1024  # rays per step (N_rand)
    max_steps: int = 1000
    lrate: float = 5e-4
    # lr = lrate * 0.1 ** (step / lrate_decay_steps); 0: 2.5 max_steps, NeRF's blender
    # ratio (500k for 200k steps), so that a longer run decays over its own length
    lrate_decay_steps: int = 0
    precrop_iters: int = 0
    precrop_frac: float = 0.5
    log_every: int = 50
    image_every: int = 250
    ckpt_every: int = 250
    keep_checkpoints: int = 3
    precision: str = "auto"  # precision.py: mixed_bfloat16 where it pays, else float32
    max_bad_steps: int = 20  # consecutive NaN/Inf steps before the run stops
    strategy: str = "default"
    eval_max_images: int = 0  # 0: the whole test split
    fresh: bool = False  # start over: move the run's checkpoints aside first
    stall_steps: int = 200  # warn when a stage has not learned for this many steps (0: off)

    @property
    def decay_steps(self) -> int:
        return self.lrate_decay_steps or max(round(2.5 * self.max_steps), 1)


@dataclasses.dataclass(frozen=True)
class Config:
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def validate(self) -> "Config":
        """Raise ConfigError (one line, with the fix) on an invalid combination."""
        r, m, t, d = self.render, self.model, self.train, self.data
        _choice("method", r.method, METHODS)
        _choice("precision", t.precision, PRECISIONS)
        _choice("density_activation", m.density_activation, DENSITY_ACTIVATIONS)
        _choice("dataset_type", d.dataset_type, DATASET_TYPES)
        _choice("strategy", t.strategy, STRATEGIES)
        _choice("ray_clip", r.ray_clip, RAY_CLIPS)
        for section in (d, m, r, t):
            for f in dataclasses.fields(section):
                if f.name in RANGES:
                    check_range(f.name, getattr(section, f.name))
        if any(not 0 <= skip <= 64 for skip in m.skips):
            raise ConfigError(f"--skips={','.join(map(str, m.skips))}: each skip must be a "
                              "layer index in [0, 64]")
        for stage, n in [("coarse", r.n_samples), ("fine", r.n_samples + r.n_importance)]:
            k = r.stage_pool_factor(stage)
            if stage == "fine" and r.n_importance == 0:
                continue
            if n % k:
                flag = "n_samples" if stage == "coarse" else "n_samples + n_importance"
                raise ConfigError(
                    f"{flag}={n} is not divisible by --pool_factor={k} ({stage} stage): "
                    f"choose sample counts that are multiples of {k}")
        if r.render_step < 0 and r.render_step != -1:
            raise ConfigError(f"--render_step={r.render_step} must be a step in world units "
                              "(> 0), 0 (n_samples per ray) or -1 (the box diagonal / 1024)")
        if r.use_grid and r.render_step != 0 and r.n_importance > 0:
            raise ConfigError("--method=cheaper_occ samples along the grid (--render_step), "
                              "which has no fine stage: set --n_importance=0, or "
                              "--render_step=0 for n_samples per ray with a fine stage")
        if r.aabb and (len(r.aabb) != 6 or not all(math.isfinite(x) for x in r.aabb)
                       or any(lo >= hi for lo, hi in zip(r.aabb[:3], r.aabb[3:]))):
            raise ConfigError(f"--aabb={','.join(str(a) for a in r.aabb)} must be 6 finite "
                              "numbers xmin,ymin,zmin,xmax,ymax,zmax with each min below its "
                              "max")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        def build(sub_cls, values: Optional[dict]) -> Any:
            values = dict(values or {})
            names = {f.name: f for f in dataclasses.fields(sub_cls)}
            unknown = set(values) - set(names)
            if unknown:
                raise ConfigError(f"unknown {sub_cls.__name__} keys: {sorted(unknown)}")
            for key in ("skips", "aabb"):
                if key in values:
                    values[key] = tuple(values[key])
            return sub_cls(**values)

        return cls(data=build(DataConfig, d.get("data")),
                   model=build(ModelConfig, d.get("model")),
                   render=build(RenderConfig, d.get("render")),
                   train=build(TrainConfig, d.get("train")))

    def replace(self, **sections: dict) -> "Config":
        """A copy with fields of sections replaced: cfg.replace(train={"max_steps": 2})."""
        out = {}
        for name in ("data", "model", "render", "train"):
            current = getattr(self, name)
            out[name] = dataclasses.replace(current, **sections.get(name, {}))
        return Config(**out)


# The accepted range of every numeric setting, as an interval ('[' and ']' include the
# end, '(' and ')' exclude it; inf: no upper bound). Checked at configuration time, so a
# bad value is one line naming the flag, not an error deep inside TensorFlow.
RANGES = {
    # data
    "downscale": "[1, 64]", "testskip": "[1, 100000]", "llff_factor": "[1, 64]",
    "llffhold": "[1, 100000]", "procedural_size": "[4, 2048]",
    # model
    "netdepth": "[1, 64]", "netwidth": "[1, 8192]", "netdepth_fine": "[0, 64]",
    "netwidth_fine": "[0, 8192]", "multires": "[0, 24]", "multires_views": "[0, 24]",
    "raw_noise_std": "[0, 1000]",
    # render
    "n_samples": "[1, 8192]", "n_importance": "[0, 8192]", "chunk": "[1, 4194304]",
    "pool_factor": "[1, 64]", "mask_threshold": "[0, 1e6]", "occ_resolution": "[1, 512]",
    "occ_threshold": "[0, 1e6]", "occ_decay": "(0, 1]", "occ_warmup": "[0, inf)",
    "occ_update_every": "[1, inf)", "occ_update_fraction": "(0, 1]", "early_stop": "[0, 1)",
    "march_segments": "[0, 256]", "render_step": "[-1, 1000]",
    "points_per_ray": "[-1, 100000]",
    # train
    "seed": "[0, 2147483647]", "batch_size": "[1, 16777216]", "max_steps": "[0, 1e9]",
    "lrate": "(0, 1]", "lrate_decay_steps": "[0, 1e12]", "precrop_iters": "[0, inf)",
    "precrop_frac": "(0, 1]", "log_every": "[1, inf)", "image_every": "[0, inf)",
    "ckpt_every": "[0, inf)", "keep_checkpoints": "[1, 1000]", "max_bad_steps": "[1, inf)",
    "eval_max_images": "[0, inf)", "stall_steps": "[0, inf)",
}


def check_range(name: str, value, spec: str = "") -> None:
    """Raise ConfigError unless value lies in spec, default RANGES[name] (NaN never does);
    entry points check their own flags with it too."""
    spec = spec or RANGES[name]
    lo_s, hi_s = (x.strip() for x in spec[1:-1].split(","))
    lo, hi = float(lo_s), float(hi_s)
    ok = ((value >= lo if spec[0] == "[" else value > lo) and
          (value <= hi if spec[-1] == "]" else value < hi))
    if not ok:  # also for NaN, which fails every comparison
        raise ConfigError(f"--{name}={value} is out of range: it must lie in {spec}")


def _choice(name: str, value: str, allowed: Tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"--{name}={value!r} is not one of {', '.join(allowed)}")
