"""What a method is: its defaults, its parts, and the registry that names it.

A Method owns every choice that makes one method differ from another, so that the rest
of the package asks it instead of testing its name (nerfstudio's models are the model):

    method.defaults                  the settings it fills where the config leaves them
                                     open (declared None, or a choice of 'auto')
    method.validate(cfg)             its own one-line ConfigErrors
    method.for_scene(cfg, scene, box, log) -> cfg   what it derives from the scene
    method.build_field(cfg, stage, policy, box)     the field of a stage
    method.build_sampler(cfg, scene, box, step)     its sampler (rendering/samplers.py)
    method.train_render_options(cfg)                what a train step renders besides rgb
    method.losses(cfg, rendered, target)            its loss terms by name
    method.make_optimizer(cfg, variables)
    method.fixed_precision(cfg)      (policy, why) where --precision=auto has no choice
    method.hooks(trainer)            the loop hooks it brings (methods/hooks.py)

A new method is one module that subclasses Method (or a method it extends) and calls
register(); cheaper_nerf_tf/methods/__init__.py imports the built-in ones.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import keras
import tensorflow as tf

from cheaper_nerf_tf import config as config_lib
from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.fields.nerf import NeRFField
from cheaper_nerf_tf.methods import optimizers
from cheaper_nerf_tf.rendering import samplers

Logger = Callable[[str], None]
# the value a setting has while it is the method's to fill (see Config's docstring)
OPEN = (None, "auto")
# the section of every setting, for defaults given by name
_SECTION = {f.name: section for section, f in config_lib.settings()}


class Method:
    """vanilla NeRF's choices; other methods subclass it and change what they change.

    Class attributes:
      name: the --method value.
      defaults: {setting: value} merged over the parent classes' (a subclass lists
        only what it changes).
      grid: an occupancy grid prunes the samples before the field.
      shape_groups: the SHAPE_RULES groups (config.py) of settings that decide this
        method's variables besides the always-rules ('grid', 'hash').
      fine_stage: whether --n_importance > 0 (a fine field) is allowed.
      bf16_warmup: whether, under --precision=auto, the steps before the grid's first
        refresh may run in bfloat16 while the rest runs in float32 (precision.py).
      unbounded: whether it models a 360 scene (its fields on contracted points,
        training/setup.py's kind_defaults).
    """

    name = ""
    defaults: Mapping[str, Any] = {"pool_factor": 1, "density_mask": False,
                                   "ray_clip": "none", "occ_warmup": 0, "render_step": 0.0,
                                   "march_segments": 0, "lrate": 5e-4, "weight_decay": 0.0}
    grid = False
    shape_groups: frozenset = frozenset()
    fine_stage = True
    bf16_warmup = False
    unbounded = False

    @classmethod
    def all_defaults(cls) -> Dict[str, Any]:
        """defaults merged along the class's bases, the nearest last."""
        out: Dict[str, Any] = {}
        for klass in reversed(cls.__mro__):
            out.update(vars(klass).get("defaults", {}))
        return out

    # --- configuration -------------------------------------------------------------------
    def resolve(self, cfg: Config) -> Config:
        """cfg with the settings it leaves open filled from this method's defaults, then
        checked (Config.validate and validate)."""
        sections: Dict[str, Dict[str, Any]] = {}
        for name, value in self.all_defaults().items():
            section = _SECTION[name]
            if getattr(getattr(cfg, section), name) in OPEN:
                sections.setdefault(section, {})[name] = value
        cfg = cfg.replace(**sections).validate()
        self.validate(cfg)
        return cfg

    def validate(self, cfg: Config) -> None:
        """Raise ConfigError (one line, with the fix) where cfg does not suit the method."""
        if not self.fine_stage and cfg.render.n_importance > 0:
            raise ConfigError(f"--method={self.name} has one field and no fine stage: set "
                              "--n_importance=0")

    def for_scene(self, cfg: Config, scene, box, log: Logger) -> Config:
        """cfg with what the method derives from the scene (its `box` [2, 3] or None)."""
        return cfg

    # --- parts ---------------------------------------------------------------------------
    def build_field(self, cfg: Config, stage: str, policy: str, box=None):
        """The field of one stage ('coarse' or 'fine'), built for its sample count."""
        m, fine = cfg.model, stage == "fine"
        n = cfg.render.n_samples + (cfg.render.n_importance if fine else 0)
        field = NeRFField(depth=m.fine_depth if fine else m.netdepth,
                          width=m.fine_width if fine else m.netwidth, skips=m.skips,
                          use_viewdirs=m.use_viewdirs, multires=m.multires,
                          multires_views=m.multires_views,
                          pool_factor=cfg.render.stage_pool_factor(stage),
                          density_activation=m.density_activation, dtype=policy, name=stage)
        return field.build_for(n)

    def build_sampler(self, cfg: Config, scene, box, step) -> samplers.Sampler:
        """The run's sampler over box [2, 3] (None: the scene has no box); step: the
        run's step variable, for samplers that follow it. NeRF's: stratified, and
        coarse-to-fine with --n_importance."""
        return samplers.from_config(cfg.render)

    def train_render_options(self, cfg: Config) -> Dict[str, Any]:
        """What a train step asks of rendering besides the rays (pipeline.render_rays's
        keywords): the reference's density noise, and the per-ray distortion and
        skipped stretch's optical depth where losses() uses them."""
        return {"noise_std": cfg.model.raw_noise_std or 0.0,
                "distortion": (cfg.train.distortion or 0.0) > 0,
                "empty_near": (cfg.train.empty_near or 0.0) > 0}

    def losses(self, cfg: Config, rendered, target: tf.Tensor) -> Dict[str, tf.Tensor]:
        """The loss terms of a training batch by name, in the order they are summed
        (nerfstudio's get_loss_dict): rgb_<stage>, each pass's mean squared error
        against target [R, 3]; distortion, mip-NeRF 360's on the final pass, weighted by
        --distortion where it is on; empty_near, the density left before the near bound
        (--empty_near). rendered: the batch's RayOutputs. (--weight_decay
        is the optimizer's, decoupled from the loss.)"""
        out = {f"rgb_{stage}": tf.reduce_mean(tf.square(o.rgb - target))
               for stage, o in rendered.stages().items()}
        if (cfg.train.distortion or 0.0) > 0:
            out["distortion"] = cfg.train.distortion * tf.reduce_mean(
                tf.cast(rendered.final.distortion, tf.float32))
        if (cfg.train.empty_near or 0.0) > 0:
            out["empty_near"] = cfg.train.empty_near * tf.reduce_mean(
                rendered.terms["skipped_depth"])
        return out

    def make_optimizer(self, cfg: Config, variables: Sequence = ()) -> keras.optimizers.Optimizer:
        """Adam on NeRF's decay of --lrate, --weight_decay on the MLP kernels only
        (variables: the fields' trainable ones, to exclude the rest), loss-scaled under
        mixed_float16."""
        opt = keras.optimizers.Adam(learning_rate=optimizers.lr_schedule(cfg.train.lrate, cfg),
                                    weight_decay=cfg.train.weight_decay or None)
        return optimizers.loss_scaled(cfg, optimizers.kernels_only(opt, variables))

    def fixed_precision(self, cfg: Config) -> Optional[Tuple[str, str]]:
        """(policy, why) where this method decides --precision=auto alone; None: the
        machine and the step's size decide (training/precision.py)."""
        return None

    def hooks(self, trainer) -> List:
        """The hooks this method adds to the training loop, before the loop's own."""
        return []


_REGISTRY: Dict[str, Method] = {}


def register(method: Method) -> Method:
    """Make `method` available as --method=<method.name> (a new name, or a replacement
    of the same class)."""
    if not method.name:
        raise ValueError("a method needs a name")
    old = _REGISTRY.get(method.name)
    if old is not None and type(old) is not type(method):
        raise ValueError(f"--method={method.name} is already {type(old).__name__}")
    _REGISTRY[method.name] = method
    return method


def unregister(name: str) -> None:
    """Forget a registered method (tests register toy ones)."""
    _REGISTRY.pop(name, None)


def names() -> Tuple[str, ...]:
    return tuple(_REGISTRY)


def get(name: str) -> Method:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"--method={name!r} is not one of {', '.join(_REGISTRY)}") from None


def resolve(cfg: Config) -> Config:
    """cfg with its method's defaults filled and every check made; idempotent."""
    return get(cfg.render.method).resolve(cfg)


def render_config(**settings) -> config_lib.RenderConfig:
    """RenderConfig(**settings) as resolve fills it (for code that renders without a run)."""
    return resolve(Config(render=config_lib.RenderConfig(**settings))).render


def shape_groups(method_name: Optional[str]) -> frozenset:
    """The shape groups of a method by name; empty for one not registered (an old run's
    config may name a method this version no longer has)."""
    method = _REGISTRY.get(method_name or "")
    return method.shape_groups if method is not None else frozenset()
