"""One typed configuration, built once from flags at the entry point.

Every setting is declared once, here: its default, its help text (the flag's), its
accepted range or choices, and whether it decides the variables a checkpoint holds. The
absl flags (cli/flags.py), the range checks (Config.validate) and the resume check
(training/checkpoints.py) are all generated from these declarations. Library code takes
these dataclasses (or plain arguments), never the parsed flags. Defaults follow the NeRF
TensorFlow reference implementation where it has one; a setting declared None (or
ray_clip's 'auto') is the method's: methods.resolve fills it from the method's defaults
(cheaper_nerf_tf/methods), and a run's recorded config holds what was used.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, Iterator, Optional, Tuple

from cheaper_nerf_tf.config_fields import (  # noqa: F401  (the declarations' helpers)
    SHAPE_GROUPS,
    SHAPE_RULES,
    check_fields,
    check_range,
    setting,
)
from cheaper_nerf_tf.config_sections import (  # noqa: F401  (re-exported)
    DATASET_TYPES,
    DENSITY_ACTIVATIONS,
    SCENE_KINDS,
    DataConfig,
    HashConfig,
    ModelConfig,
    ProposalConfig,
)
from cheaper_nerf_tf.errors import ConfigError

RAY_CLIPS = ("auto", "aabb", "none")
PRECISIONS = ("auto", "float32", "mixed_bfloat16", "mixed_float16")
CONTRACTIONS = ("auto", "none", "linf", "l2")  # fields/contraction.py
SPACINGS = ("auto", "linear", "piecewise")  # rendering/proposal.py
STRATEGIES = ("default", "mirrored", "multi_worker")
KERNELS = ("auto", "native", "tf")


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    method: str = setting("vanilla", "vanilla NeRF, Cheaper-NeRF (cheaper), Cheaper-NeRF with "
                          "an occupancy grid (cheaper_occ), that with the hash-grid field "
                          "(cheaper_hash), or the hash field sampled by proposal networks "
                          "(cheaper_prop); methods.names() lists every registered one.",
                          shapes="always")
    n_samples: int = setting(64, "Coarse samples per ray.", range="[1, 8192]")
    n_importance: int = setting(0, "Extra fine samples (0: no fine MLP).", range="[0, 8192]",
                                shapes="presence")
    perturb: bool = setting(True, "Jitter stratified samples during training.")
    lindisp: bool = setting(False, "Sample linearly in disparity.")
    chunk: int = setting(4096, "Rays per forward pass when rendering images.",
                         range="[1, 4194304]")
    pool_factor: Optional[int] = setting(None, "Consecutive samples averaged into one field "
                                         "point (default: the method's: 4 for cheaper and "
                                         "cheaper_occ, 1 for vanilla and cheaper_hash, whose "
                                         "field measured better unpooled; "
                                         "docs/hash-field.md).", range="[1, 64]")
    pool_coarse: bool = setting(True, "Cheaper-NeRF: pool the coarse samples.")
    pool_fine: bool = setting(True, "Cheaper-NeRF: pool the fine samples.")
    density_mask: Optional[bool] = setting(None, "Drop samples with sigma <= --mask_threshold "
                                           "before compositing (default: the method's: off "
                                           "for vanilla, on for the others).")
    mask_threshold: float = setting(0.0, "Cheaper-NeRF: drop samples with sigma <= threshold "
                                    "before compositing.", range="[0, 1e6]")
    ray_clip: str = setting("auto", "Clip rays to the scene box (auto: the method's, where "
                            "its occupancy grid covers the box; never on a 360 scene).",
                            choices=RAY_CLIPS)
    contraction: str = setting("auto", "Hash fields: contract points before the box "
                               "(fields/contraction.py; auto: linf on a 360 scene, else "
                               "none).", choices=CONTRACTIONS)
    spacing: str = setting("auto", "Proposal sampling: linear in t, or piecewise (nerfacto's: "
                           "linear to 1, then in disparity; auto: piecewise on a 360 scene).",
                           choices=SPACINGS)
    near_scaling: Optional[bool] = setting(None, "Proposal sampling: scale the field's "
                                           "gradients near the cameras by min(1, distance^2) "
                                           "(against floaters; default: the scene kind's).")
    near_scaling_reach: float = setting(0.25, "Proposal sampling: the distance from a camera "
                                        "within which --near_scaling scales, by (distance / "
                                        "reach)^2 (scene units: a 360 scene's cameras lie in "
                                        "[-1, 1]^3; Floaters No More's is 1).",
                                        range="(0, 1e6]")
    aabb: Tuple[float, ...] = setting((), "Scene box xmin,ymin,zmin,xmax,ymax,zmax (default: "
                                      "the scene's own).")
    occ_resolution: int = setting(64, "Grid methods: grid cells per axis.", range="[1, 512]",
                                  shapes="grid")
    occ_threshold: float = setting(0.01, "Grid methods: opacity (sigma * step) at or below "
                                   "which a cell is empty.", range="[0, 1e6]")
    occ_decay: float = setting(0.95, "Grid methods: per-visit decay of a cell's estimate.",
                               range="(0, 1]")
    occ_warmup: Optional[int] = setting(None, "Grid methods: steps before the first refresh "
                                        "(nothing is pruned before it; default: the "
                                        "method's: 200 for cheaper_occ, 64 for cheaper_hash, "
                                        "whose field learns the coarse shape sooner; "
                                        "docs/hash-field.md).", range="[0, inf)")
    occ_update_every: int = setting(16, "Grid methods: steps between grid refreshes.",
                                    range="[1, inf)")
    occ_update_fraction: float = setting(0.0625, "Grid methods: random cells per refresh, as a "
                                         "fraction of all (and as many occupied ones).",
                                         range="(0, 1]")
    render_step: Optional[float] = setting(None, "Grid methods: world units between "
                                           "samples, kept where the grid is occupied "
                                           "(marching.py; -1: the box diagonal / 1024; 0: "
                                           "--n_samples per ray, pruned; default: the "
                                           "method's: 0 for cheaper_occ, -1 for cheaper_hash, "
                                           "measured better there; docs/hash-field.md).",
                                           range="[-1, 1000]")
    points_per_ray: int = setting(-1, "Grid methods: bound on MLP points per ray in a training "
                                  "batch, kept by pooling more than --pool_factor: marching, "
                                  "at every step; with --n_samples, until the grid's first "
                                  "refresh (-1: 16 when marching, none with --n_samples; "
                                  "0: none).", range="[-1, 100000]")
    early_stop: float = setting(1e-4, "Grid methods: stop rays whose transmittance is below "
                                "this (0: off).", range="[0, 1)")
    kernels: str = setting("auto", "The CPU's hot loops, the hash encoding, the grid "
                           "marcher and its compositing: native (C++ ops, built by make install), tf "
                           "(TensorFlow's ops: the reference), auto (native where they "
                           "build and no GPU is visible; cheaper_nerf_tf/native).",
                           choices=KERNELS)
    march_segments: Optional[int] = setting(None, "Grid methods: pieces a ray is marched in "
                                            "for early stopping (0: 4 when marching with "
                                            "--render_step, 1 with --n_samples, whose pruned "
                                            "rays keep ~2 points; default: the method's: 0, "
                                            "and 1 for cheaper_hash).", range="[0, 256]")

    def stage_pool_factor(self, stage: str) -> int:
        """--pool_factor where the stage ('coarse', 'fine') pools (--pool_<stage>), else 1."""
        if self.pool_factor is None:
            self.require_resolved()
        enabled = self.pool_coarse if stage == "coarse" else self.pool_fine
        return self.pool_factor if enabled else 1

    def require_resolved(self) -> None:
        """Raise ValueError while a method's setting is open (None, ray_clip 'auto'); the
        scene kind's (near_scaling) are filled from the scene later, and read as off
        while open."""
        open_ = [f.name for f in dataclasses.fields(self)
                 if getattr(self, f.name) is None and f.name != "near_scaling"]
        if open_ or self.ray_clip == "auto":
            raise ValueError(f"RenderConfig(method={self.method!r}) leaves "
                             f"{', '.join(open_ or ['ray_clip'])} to the method: resolve it "
                             "first (cheaper_nerf_tf.methods.resolve)")

    def marches(self, aabb) -> bool:
        """Whether a run's grid is sampled along (marching.march), not n_samples per ray."""
        return self.render_step != 0 and aabb is not None

    def budget_per_ray(self, marching: bool) -> int:
        """--points_per_ray, or its default for the sampler (-1)."""
        return self.points_per_ray if self.points_per_ray >= 0 else (16 if marching else 0)

    def segments(self, marching: bool) -> int:
        """--march_segments, or for 0: 4 pieces when marching, 1 with n_samples per ray."""
        return self.march_segments or (4 if marching else 1)

    @property
    def clips_rays(self) -> bool:
        self.require_resolved()
        return self.ray_clip == "aabb"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    run_dir: str = setting("", "Run folder; default runs/<scene>-<method>.")
    seed: int = setting(0, "Seed of every random choice.", range="[0, 2147483647]")
    batch_size: int = setting(1024, "Rays per step (N_rand).", range="[1, 16777216]")
    max_steps: int = setting(1000, "Train until this step.", range="[0, 1e9]")
    lrate: Optional[float] = setting(None, "Adam learning rate (default: the method's: 5e-4, "
                                     "NeRF's, for the NeRF MLP methods; 1e-2, Instant-NGP's, "
                                     "for cheaper_hash).", range="(0, 1]")
    weight_decay: Optional[float] = setting(None, "Weight decay of the MLP kernels (not the "
                                            "biases, not a hash table; default: the "
                                            "method's: 0, and 1e-6 for cheaper_hash).",
                                            range="[0, 1]")
    lrate_decay_steps: int = setting(0, "lr = lrate * 0.1 ** (step / this) (0: 2.5 x "
                                     "max_steps, NeRF's blender ratio, so that a longer run "
                                     "decays over its own length).", range="[0, 1e12]")
    max_seconds: float = setting(0.0, "A time budget: train until this much training time "
                                 "(data and train steps, summed over resumes) has passed, "
                                 "then checkpoint (0: none; make train BUDGET=15m gives "
                                 "--budget=15m, which sets this and lifts --max_steps). The "
                                 "learning rate then decays by the elapsed fraction f of the "
                                 "budget, lr = lrate * 0.1 ** (f / 2.5): at the end 0.4x, as "
                                 "the step decay ends over --max_steps "
                                 "(--lrate_budget_end moves that end).", range="[0, 1e9]")
    lrate_budget_end: Optional[float] = setting(
        None, "Under a time budget: the learning rate's factor at its end, reached "
        "exponentially over the elapsed fraction (default: 0.1 ** (1 / 2.5) = 0.4, as the "
        "step decay ends over --max_steps).", range="(0, 1]")
    distortion: Optional[float] = setting(
        None, "Weight of mip-NeRF 360's distortion loss on the final pass's weights, added "
        "to the photometric loss (rendering/regularizers.py; in the rays' own parameter, or "
        "the piecewise spacing's s, so scene kinds want different weights; 0: off; "
        "default: the scene kind's: 0.002 on a 360 scene, nerfacto's, else 0).",
        range="[0, 1e6]")
    empty_near: Optional[float] = setting(
        None, "Weight of a penalty on the optical depth of the stretch [0, --near) each "
        "training ray skips (rendering/regularizers.py; 4 probes a ray): nothing lies that "
        "close to a camera, and fog left there is what a camera between the training ones "
        "looks through (0: off; default: the scene kind's).", range="[0, 1e6]")
    appearance: Optional[bool] = setting(
        None, "A colour transform per training photo (exposure, white balance: "
        "rendering/appearance.py), centred so that held-out views render with the mean one "
        "(default: the scene kind's: on for a 360 capture).", shapes="always")
    precrop_iters: int = setting(0, "Steps trained on centre crops.", range="[0, inf)")
    precrop_frac: float = setting(0.5, "Centre-crop fraction.", range="(0, 1]")
    log_every: int = setting(50, "Steps between progress lines and summaries.",
                             range="[1, inf)")
    image_every: int = setting(250, "Steps between held-out images (0: off).",
                               range="[0, inf)")
    ckpt_every: int = setting(250, "Steps between checkpoints.", range="[0, inf)")
    keep_checkpoints: int = setting(3, "Checkpoints kept.", range="[1, 1000]")
    precision: str = setting("auto", "MLP precision; auto: mixed_bfloat16 where the chip has "
                             "it and it pays (training/precision.py).", choices=PRECISIONS,
                             shapes="loss_scale")
    max_bad_steps: int = setting(20, "Consecutive NaN/Inf steps that stop the run.",
                                 range="[1, inf)")
    strategy: str = setting("default", "tf.distribute strategy.", choices=STRATEGIES)
    eval_max_images: int = setting(0, "Score the first N test images (0: --eval_stride's).",
                                   range="[0, inf)")
    eval_stride: int = setting(8, "make eval and make train score every Nth test view at "
                               "full size (all where that leaves under 25).", range="[1, inf)")
    view_factor: int = setting(0, "Downscale of the views make train renders for a person "
                               "(TensorBoard's held-out view, the final test views): 0 = "
                               "auto, on a CPU the smallest factor that brings the longer "
                               "side to 200 px or less, full size on a GPU; 1 = full size. "
                               "A view below full size is a preview: every PSNR printed or "
                               "logged is scored at full size.", range="[0, 64]")
    viewer: bool = setting(False, "Serve the interactive viewer while training (renders "
                           "from the current weights; make view serves a checkpoint).")
    viewer_port: int = setting(8080, "The viewer's port.", range="[1, 65535]")
    viewer_host: str = setting("localhost", "The viewer's address: localhost, or 0.0.0.0 to "
                               "share it with the network (anyone who reaches it sees the "
                               "scene and the training cameras' images).")
    fresh: bool = setting(False, "Start the run over: move its checkpoints aside first "
                          "(without it, a run resumes from its newest readable checkpoint).")
    stall_steps: int = setting(200, "Warn when a stage's density stays 0, or its PSNR flat "
                               "while another stage improves, for this many steps (0: never).",
                               range="[0, inf)")

    @property
    def decay_steps(self) -> int:
        return self.lrate_decay_steps or max(round(2.5 * self.max_steps), 1)


SECTIONS = {"data": DataConfig, "model": ModelConfig, "hash": HashConfig,
            "proposal": ProposalConfig, "render": RenderConfig, "train": TrainConfig}


def settings() -> Iterator[Tuple[str, dataclasses.Field]]:
    """Every setting as (section name, its dataclass field), in declaration order."""
    for name, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            yield name, f


# the accepted range of every numeric setting, from the declarations above
RANGES: Dict[str, str] = {f.name: f.metadata["range"] for _, f in settings()
                          if f.metadata["range"]}


@dataclasses.dataclass(frozen=True)
class Config:
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    hash: HashConfig = dataclasses.field(default_factory=HashConfig)
    proposal: ProposalConfig = dataclasses.field(default_factory=ProposalConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def validate(self) -> "Config":
        """Raise ConfigError (one line, with the fix) on an invalid combination."""
        r, m = self.render, self.model
        for name in SECTIONS:
            check_fields(getattr(self, name))
        if any(not 0 <= skip <= 64 for skip in m.skips):
            raise ConfigError(f"--skips={','.join(map(str, m.skips))}: each skip must be a "
                              "layer index in [0, 64]")
        for stage, n in [("coarse", r.n_samples), ("fine", r.n_samples + r.n_importance)]:
            if r.pool_factor is None or (stage == "fine" and r.n_importance == 0):
                continue
            k = r.stage_pool_factor(stage)
            if n % k:
                flag = "n_samples" if stage == "coarse" else "n_samples + n_importance"
                raise ConfigError(
                    f"{flag}={n} is not divisible by --pool_factor={k} ({stage} stage): "
                    f"choose sample counts that are multiples of {k}")
        if r.render_step is not None and r.render_step < 0 and r.render_step != -1:
            raise ConfigError(f"--render_step={r.render_step} must be a step in world units "
                              "(> 0), 0 (n_samples per ray) or -1 (the box diagonal / 1024)")
        if self.train.max_seconds > 0 and self.train.lrate_decay_steps > 0:
            raise ConfigError(f"--lrate_decay_steps={self.train.lrate_decay_steps} counts "
                              f"steps, but --max_seconds={self.train.max_seconds:g} decays the "
                              "learning rate by the elapsed fraction of the budget: leave "
                              "--lrate_decay_steps at 0")
        if self.train.lrate_budget_end is not None and self.train.max_seconds <= 0:
            raise ConfigError(f"--lrate_budget_end={self.train.lrate_budget_end:g} shapes the "
                              "decay over a time budget: give --budget (BUDGET=15m) or "
                              "--max_seconds, or leave it out")
        if self.proposal.prop_samples is not None and (any(
                not 1 <= n <= 8192 for n in self.proposal.prop_samples)
                or not self.proposal.prop_samples):
            raise ConfigError(f"--prop_samples={','.join(map(str, self.proposal.prop_samples))}"
                              ": give one or more samples-per-ray counts, each in [1, 8192]")
        h = self.hash
        if 0 < h.hash_max_res < h.hash_min_res:
            raise ConfigError(f"--hash_max_res={h.hash_max_res} is below --hash_min_res="
                              f"{h.hash_min_res}: the finest level must be at least as fine")
        if r.aabb and (len(r.aabb) != 6 or not all(math.isfinite(x) for x in r.aabb)
                       or any(lo >= hi for lo, hi in zip(r.aabb[:3], r.aabb[3:]))):
            raise ConfigError(f"--aabb={','.join(str(a) for a in r.aabb)} must be 6 finite "
                              "numbers xmin,ymin,zmin,xmax,ymax,zmax with each min below its "
                              "max")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        def build(sub_cls, values: Optional[dict]) -> Any:
            values = dict(values or {})
            names = {f.name: f for f in dataclasses.fields(sub_cls)}
            unknown = set(values) - set(names)
            if unknown:
                raise ConfigError(f"unknown {sub_cls.__name__} keys: {sorted(unknown)}")
            for key, value in values.items():
                if isinstance(value, list):  # JSON has no tuples
                    values[key] = tuple(value)
            return sub_cls(**values)

        return cls(**{name: build(sub, d.get(name)) for name, sub in SECTIONS.items()})

    def replace(self, **sections: dict) -> "Config":
        """A copy with fields of sections replaced: cfg.replace(train={"max_steps": 2})."""
        return Config(**{name: dataclasses.replace(getattr(self, name),
                                                   **sections.get(name, {}))
                         for name in SECTIONS})
