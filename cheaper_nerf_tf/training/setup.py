"""A run's config with nothing left to decide: resolved once, before anything is built.

    resolve(config, scene=None, log) -> RunSetup

Resolving fills in what the scene's kind decides (methods/kinds.py), the method's defaults, --precision=auto (this machine's chip and the
points a step evaluates), --kernels=auto (whether the native kernels load), the scene
(loaded unless given), its box, and what the method derives from the scene (the hash
field's finest level), and says each auto choice in one line. A Run (run.py) only
builds from a RunSetup; an entry point resolves first, so what was chosen is printed
before the fields are built.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np

from cheaper_nerf_tf import methods, native
from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.data import Scene, load_scene
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.methods import kinds
from cheaper_nerf_tf.training import precision, rundir

Logger = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class RunSetup:
    """cfg: resolved (no 'auto', the method's defaults in place); scene; aabb [2, 3]: the
    box rays are clipped to and the grid covers (None where the scene has none);
    warm_policy: the MLPs' policy until the grid's first refresh, where it differs from
    the run's (--precision=auto for cheaper_occ); precision_choice: what auto chose and
    why ('' when the precision was given)."""

    cfg: Config
    scene: Scene
    aabb: Optional[np.ndarray]
    warm_policy: Optional[str] = None
    precision_choice: str = ""

    @property
    def method(self) -> methods.Method:
        return methods.get(self.cfg.render.method)


def scene_box(cfg: Config, scene: Scene) -> Optional[np.ndarray]:
    """[2, 3] the box rays are clipped to and the grid covers: --aabb, else the scene's."""
    if cfg.render.aabb:
        return np.asarray(cfg.render.aabb, np.float32).reshape(2, 3)
    return None if scene.aabb is None else np.asarray(scene.aabb, np.float32).reshape(2, 3)


def resolve(config: Config, scene: Optional[Scene] = None, log: Logger = print) -> RunSetup:
    """The RunSetup of config (see the module docstring); a ConfigError in one line when
    the settings cannot run (the native kernels asked for and missing, a grid method on a
    scene without a box, a bounded method on a 360 scene)."""
    method = methods.get(config.render.method)
    scene = scene if scene is not None else load_scene(config.data, log)
    run_dir = config.train.run_dir or rundir.default_run_dir(config.data.scene,
                                                            config.render.method)
    config = config.replace(**rundir.recorded_open_settings(run_dir, config))
    cfg = method.resolve(kinds.kind_defaults(config, scene, log))
    warm, choice = None, ""
    if cfg.train.precision == "auto":
        policy, why = precision.resolve(cfg)
        warm = precision.warmup_policy(cfg, policy)
        cfg = cfg.replace(train={"precision": policy})
        choice = f"--precision=auto: {policy} ({why})"
        if warm:
            choice += (f"; its {cfg.render.occ_warmup} warm-up steps (nothing pruned yet) "
                       f"in {warm}")
        log(choice)
    try:
        kernels = native.resolve(cfg.render.kernels)
    except ValueError as e:
        raise ConfigError(f"--kernels=native: {e}; use --kernels=auto or tf") from None
    if kernels != cfg.render.kernels:
        log(f"--kernels=auto: {kernels}" + ("" if kernels == "native" else
                                            f" ({native.why_not()})"))
        cfg = cfg.replace(render={"kernels": kernels})
    aabb = scene_box(cfg, scene)
    r = cfg.render
    if (method.grid or r.clips_rays) and aabb is None:
        why = f"--method={r.method}" if method.grid else f"--ray_clip={r.ray_clip}"
        raise ConfigError(f"{why} needs the scene's bounding box and {scene.name} has none: "
                          "pass --aabb=xmin,ymin,zmin,xmax,ymax,zmax")
    cfg = method.for_scene(cfg, scene, aabb, log)
    return RunSetup(cfg, scene, aabb, warm, choice)
