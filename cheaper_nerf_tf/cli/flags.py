"""Every absl flag, defined once, and the one function that turns them into a Config.

Per-scene flagfiles (experiments/configs/<scene>.flags) set some of these; flags given
on the command line after --flagfile override the file.
"""

from __future__ import annotations

import dataclasses

from absl import flags

from cheaper_nerf_tf import config as config_lib


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Define the flags in flag_values (idempotent, so entry points can share them)."""
    if "max_steps" in flag_values:
        return
    fv = flag_values

    def define(kind, *args, **kwargs):
        getattr(flags, f"DEFINE_{kind}")(*args, flag_values=fv, **kwargs)

    d, m, r, t = (config_lib.DataConfig(), config_lib.ModelConfig(),
                  config_lib.RenderConfig(), config_lib.TrainConfig())
    # data
    define("string", "scene", d.scene, "Scene name: embedded, a Blender scene (lego, "
           "drums, ...) or an LLFF scene (fern, flower, ...).")
    define("string", "data_dir", d.data_dir, "Scene folder; default data/<layout>/<scene>.")
    define("enum", "dataset_type", d.dataset_type, config_lib.DATASET_TYPES,
           "Scene layout; auto guesses from the name or the folder.")
    define("bool", "white_bkgd", d.white_bkgd, "Blender: composite over white (else black).")
    define("integer", "downscale", d.downscale, "Blender: area-downscale factor (2 = half_res).")
    define("integer", "testskip", d.testskip, "Blender: keep every Nth val/test frame.")
    define("integer", "llff_factor", d.llff_factor, "LLFF: read images_<factor>/.")
    define("integer", "llffhold", d.llffhold, "LLFF: every Nth image is held out for test.")
    define("bool", "spherify", d.spherify, "LLFF: 360-degree capture.")
    define("bool", "ndc", d.ndc, "LLFF: use normalized device coordinates.")
    define("integer", "procedural_size", d.procedural_size, "Embedded scene image size.")
    # model
    define("integer", "netdepth", m.netdepth, "Layers of the coarse MLP.")
    define("integer", "netwidth", m.netwidth, "Units per layer of the coarse MLP.")
    define("integer", "netdepth_fine", m.netdepth_fine,
           "Layers of the fine MLP (0: as many as the coarse one).")
    define("integer", "netwidth_fine", m.netwidth_fine,
           "Units per layer of the fine MLP (0: as many as the coarse one).")
    define("list", "skips", [str(s) for s in m.skips], "Layers followed by the input skip.")
    define("integer", "multires", m.multires, "Positional-encoding frequencies (points).")
    define("integer", "multires_views", m.multires_views, "Frequencies (view directions).")
    define("bool", "use_viewdirs", m.use_viewdirs, "Condition colour on the view direction.")
    define("enum", "density_activation", m.density_activation,
           config_lib.DENSITY_ACTIVATIONS, "Activation giving sigma >= 0.")
    define("float", "raw_noise_std", m.raw_noise_std, "Noise on density logits in training.")
    # render
    define("enum", "method", r.method, config_lib.METHODS,
           "vanilla NeRF, Cheaper-NeRF, or Cheaper-NeRF with an occupancy grid.")
    define("integer", "n_samples", r.n_samples, "Coarse samples per ray.")
    define("integer", "n_importance", r.n_importance, "Extra fine samples (0: no fine MLP).")
    define("bool", "perturb", r.perturb, "Jitter stratified samples during training.")
    define("bool", "lindisp", r.lindisp, "Sample linearly in disparity.")
    define("integer", "chunk", r.chunk, "Rays per forward pass when rendering images.")
    define("integer", "pool_factor", r.pool_factor, "Cheaper-NeRF: samples averaged per point.")
    define("bool", "pool_coarse", r.pool_coarse, "Cheaper-NeRF: pool the coarse samples.")
    define("bool", "pool_fine", r.pool_fine, "Cheaper-NeRF: pool the fine samples.")
    define("float", "mask_threshold", r.mask_threshold,
           "Cheaper-NeRF: drop samples with sigma <= threshold before compositing.")
    define("enum", "ray_clip", r.ray_clip, config_lib.RAY_CLIPS,
           "Clip rays to the scene box (auto: for cheaper_occ only).")
    define("list", "aabb", [str(a) for a in r.aabb],
           "Scene box xmin,ymin,zmin,xmax,ymax,zmax (default: the scene's own).")
    define("integer", "occ_resolution", r.occ_resolution, "cheaper_occ: grid cells per axis.")
    define("float", "occ_threshold", r.occ_threshold,
           "cheaper_occ: opacity (sigma * step) at or below which a cell is empty.")
    define("float", "occ_decay", r.occ_decay, "cheaper_occ: decay of a cell's estimate.")
    define("integer", "occ_warmup", r.occ_warmup, "cheaper_occ: steps before any pruning.")
    define("float", "render_step", r.render_step,
           "cheaper_occ (experimental): world units between samples, kept where the grid "
           "is occupied (-1: the box diagonal / 1024; 0: --n_samples per ray, pruned).")
    define("integer", "points_per_ray", r.points_per_ray,
           "cheaper_occ: bound on MLP points per ray in a training batch, kept by pooling "
           "more than --pool_factor: marching, at every step; with --n_samples, until the "
           "grid's first refresh (-1: 16 when marching, none with --n_samples; 0: none).")
    define("integer", "occ_update_every", r.occ_update_every,
           "cheaper_occ: steps between grid refreshes.")
    define("float", "occ_update_fraction", r.occ_update_fraction,
           "cheaper_occ: random cells per refresh, as a fraction of all (and as many "
           "occupied ones).")
    define("float", "early_stop", r.early_stop,
           "cheaper_occ: stop rays whose transmittance is below this (0: off).")
    define("integer", "march_segments", r.march_segments,
           "cheaper_occ: pieces a ray is marched in for early stopping (0: 4 when "
           "marching with --render_step, 1 with --n_samples).")
    # train
    define("string", "run_dir", t.run_dir, "Run folder; default runs/<scene>-<method>.")
    define("integer", "seed", t.seed, "Seed of every random choice.")
    define("integer", "batch_size", t.batch_size, "Rays per step.")
    define("integer", "max_steps", t.max_steps, "Train until this step.")
    define("float", "lrate", t.lrate, "Adam learning rate.")
    define("integer", "lrate_decay_steps", t.lrate_decay_steps,
           "The learning rate falls 10x every this many steps (0: 2.5 x max_steps).")
    define("integer", "precrop_iters", t.precrop_iters, "Steps trained on centre crops.")
    define("float", "precrop_frac", t.precrop_frac, "Centre-crop fraction.")
    define("integer", "log_every", t.log_every, "Steps between progress lines/summaries.")
    define("integer", "image_every", t.image_every, "Steps between held-out images (0: off).")
    define("integer", "ckpt_every", t.ckpt_every, "Steps between checkpoints.")
    define("integer", "keep_checkpoints", t.keep_checkpoints, "Checkpoints kept.")
    define("enum", "precision", t.precision, config_lib.PRECISIONS,
           "MLP precision; auto: mixed_bfloat16 where the chip has it and it pays (precision.py).")
    define("integer", "max_bad_steps", t.max_bad_steps,
           "Consecutive NaN/Inf steps that stop the run.")
    define("enum", "strategy", t.strategy, config_lib.STRATEGIES, "tf.distribute strategy.")
    define("integer", "eval_max_images", t.eval_max_images, "Images scored (0: all).")
    define("bool", "fresh", t.fresh, "Start the run over: move its checkpoints aside first "
           "(without it, a run resumes from its newest readable checkpoint).")
    define("integer", "stall_steps", t.stall_steps,
           "Warn when a stage's density stays 0, or its PSNR flat while another stage "
           "improves, for this many steps (0: never).")


def config_from_flags(values: flags.FlagValues = flags.FLAGS) -> config_lib.Config:
    """Build the typed Config from parsed flags (the only place that reads them)."""
    def section(cls):
        out = {}
        for f in dataclasses.fields(cls):
            value = values[f.name].value
            if f.name == "skips":
                value = tuple(int(s) for s in value)
            elif f.name == "aabb":
                try:
                    value = tuple(float(a) for a in value)
                except ValueError:
                    raise config_lib.ConfigError(
                        f"--aabb={','.join(value)} must be 6 numbers "
                        "xmin,ymin,zmin,xmax,ymax,zmax") from None
            out[f.name] = value
        return cls(**out)

    return config_lib.Config(data=section(config_lib.DataConfig),
                             model=section(config_lib.ModelConfig),
                             render=section(config_lib.RenderConfig),
                             train=section(config_lib.TrainConfig)).validate()


def config_from_flagfile(path: str, overrides=()) -> config_lib.Config:
    """The Config a scene's flagfile gives, with `--name=value` overrides applied after it
    (as on the command line). Parses into a private FlagValues: global flags are untouched."""
    import os

    from cheaper_nerf_tf.errors import ConfigError

    if not os.path.isfile(path):
        raise ConfigError(f"flagfile not found: {path} (scene configs live in "
                          "experiments/configs/<scene>.flags)")
    values = flags.FlagValues()
    define_flags(values)
    try:
        values(values.read_flags_from_files(["config", f"--flagfile={path}", *overrides]))
    except flags.Error as e:
        raise ConfigError(f"{path}: {e}") from None
    return config_from_flags(values)
