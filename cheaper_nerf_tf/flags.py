"""Every absl flag, defined once, and the one function that turns them into a Config.

Per-scene flagfiles (experiments/configs/<scene>.flags) set some of these; flags given
on the command line after --flagfile override the file.
"""

from __future__ import annotations

import dataclasses

from absl import flags

from cheaper_nerf_tf import config as config_lib

_DEFINED = False


def define_flags() -> None:
    """Define the flags (idempotent, so several entry points can share them)."""
    global _DEFINED
    if _DEFINED:
        return
    _DEFINED = True
    d, m, r, t = (config_lib.DataConfig(), config_lib.ModelConfig(),
                  config_lib.RenderConfig(), config_lib.TrainConfig())
    # data
    flags.DEFINE_string("scene", d.scene, "Scene name: embedded, a Blender scene (lego, "
                        "drums, ...) or an LLFF scene (fern, flower, ...).")
    flags.DEFINE_string("data_dir", d.data_dir, "Scene folder; default data/<layout>/<scene>.")
    flags.DEFINE_enum("dataset_type", d.dataset_type, config_lib.DATASET_TYPES,
                      "Scene layout; auto guesses from the name or the folder.")
    flags.DEFINE_bool("white_bkgd", d.white_bkgd, "Blender: composite over white (else black).")
    flags.DEFINE_integer("downscale", d.downscale, "Blender: area-downscale factor (2 = half_res).")
    flags.DEFINE_integer("testskip", d.testskip, "Blender: keep every Nth val/test frame.")
    flags.DEFINE_integer("llff_factor", d.llff_factor, "LLFF: read images_<factor>/.")
    flags.DEFINE_integer("llffhold", d.llffhold, "LLFF: every Nth image is held out for test.")
    flags.DEFINE_bool("spherify", d.spherify, "LLFF: 360-degree capture.")
    flags.DEFINE_bool("ndc", d.ndc, "LLFF: use normalized device coordinates.")
    flags.DEFINE_integer("procedural_size", d.procedural_size, "Embedded scene image size.")
    # model
    flags.DEFINE_integer("netdepth", m.netdepth, "Layers of the coarse MLP.")
    flags.DEFINE_integer("netwidth", m.netwidth, "Units per layer of the coarse MLP.")
    flags.DEFINE_integer("netdepth_fine", m.netdepth_fine, "Layers of the fine MLP.")
    flags.DEFINE_integer("netwidth_fine", m.netwidth_fine, "Units per layer of the fine MLP.")
    flags.DEFINE_list("skips", [str(s) for s in m.skips], "Layers followed by the input skip.")
    flags.DEFINE_integer("multires", m.multires, "Positional-encoding frequencies (points).")
    flags.DEFINE_integer("multires_views", m.multires_views, "Frequencies (view directions).")
    flags.DEFINE_bool("use_viewdirs", m.use_viewdirs, "Condition colour on the view direction.")
    flags.DEFINE_enum("density_activation", m.density_activation,
                      config_lib.DENSITY_ACTIVATIONS, "Activation giving sigma >= 0.")
    flags.DEFINE_float("raw_noise_std", m.raw_noise_std, "Noise on density logits in training.")
    # render
    flags.DEFINE_enum("method", r.method, config_lib.METHODS, "vanilla NeRF or Cheaper-NeRF.")
    flags.DEFINE_integer("n_samples", r.n_samples, "Coarse samples per ray.")
    flags.DEFINE_integer("n_importance", r.n_importance, "Extra fine samples (0: no fine MLP).")
    flags.DEFINE_bool("perturb", r.perturb, "Jitter stratified samples during training.")
    flags.DEFINE_bool("lindisp", r.lindisp, "Sample linearly in disparity.")
    flags.DEFINE_integer("chunk", r.chunk, "Rays per forward pass when rendering images.")
    flags.DEFINE_integer("pool_factor", r.pool_factor, "Cheaper-NeRF: samples averaged per point.")
    flags.DEFINE_bool("pool_coarse", r.pool_coarse, "Cheaper-NeRF: pool the coarse samples.")
    flags.DEFINE_bool("pool_fine", r.pool_fine, "Cheaper-NeRF: pool the fine samples.")
    flags.DEFINE_float("mask_threshold", r.mask_threshold,
                       "Cheaper-NeRF: drop samples with sigma <= threshold before compositing.")
    # train
    flags.DEFINE_string("run_dir", t.run_dir, "Run folder; default runs/<scene>-<method>.")
    flags.DEFINE_integer("seed", t.seed, "Seed of every random choice.")
    flags.DEFINE_integer("batch_size", t.batch_size, "Rays per step.")
    flags.DEFINE_integer("max_steps", t.max_steps, "Train until this step.")
    flags.DEFINE_float("lrate", t.lrate, "Adam learning rate.")
    flags.DEFINE_integer("lrate_decay_steps", t.lrate_decay_steps,
                         "The learning rate falls 10x every this many steps.")
    flags.DEFINE_integer("precrop_iters", t.precrop_iters, "Steps trained on centre crops.")
    flags.DEFINE_float("precrop_frac", t.precrop_frac, "Centre-crop fraction.")
    flags.DEFINE_integer("log_every", t.log_every, "Steps between progress lines/summaries.")
    flags.DEFINE_integer("image_every", t.image_every, "Steps between held-out images (0: off).")
    flags.DEFINE_integer("ckpt_every", t.ckpt_every, "Steps between checkpoints.")
    flags.DEFINE_integer("keep_checkpoints", t.keep_checkpoints, "Checkpoints kept.")
    flags.DEFINE_enum("precision", t.precision, config_lib.PRECISIONS, "MLP precision.")
    flags.DEFINE_integer("max_bad_steps", t.max_bad_steps,
                         "Consecutive NaN/Inf steps that stop the run.")
    flags.DEFINE_enum("strategy", t.strategy, config_lib.STRATEGIES, "tf.distribute strategy.")
    flags.DEFINE_integer("eval_max_images", t.eval_max_images, "Images scored (0: all).")


def config_from_flags(values: flags.FlagValues = flags.FLAGS) -> config_lib.Config:
    """Build the typed Config from parsed flags (the only place that reads them)."""
    def section(cls):
        out = {}
        for f in dataclasses.fields(cls):
            value = values[f.name].value
            if f.name == "skips":
                value = tuple(int(s) for s in value)
            out[f.name] = value
        return cls(**out)

    return config_lib.Config(data=section(config_lib.DataConfig),
                             model=section(config_lib.ModelConfig),
                             render=section(config_lib.RenderConfig),
                             train=section(config_lib.TrainConfig)).validate()
