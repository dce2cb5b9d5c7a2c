"""The sections of the Config that describe the scene and the fields: the data, the NeRF
MLP, the hash field and the proposal networks (config.py holds the rest and the Config
itself, and re-exports these)."""

from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

from cheaper_nerf_tf.config_fields import setting

DATASET_TYPES = ("auto", "blender", "llff", "transforms", "colmap", "procedural")
SCENE_KINDS = ("auto", "forward", "360", "object")  # data/scene_kind.py
DENSITY_ACTIVATIONS = ("relu", "softplus")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    scene: str = setting("embedded", "Scene name: embedded, a Blender scene (lego, drums, ...) "
                         "or an LLFF scene (fern, flower, ...).")
    data_dir: str = setting("", "Scene folder; default data/<layout>/<scene> "
                            "(data.default_data_dir).")
    dataset_type: str = setting("auto", "Scene layout; auto guesses from the name or the "
                                "folder (transforms: Instant-NGP's or nerfstudio's "
                                "transforms.json; colmap: sparse/0 beside images/).",
                                choices=DATASET_TYPES)
    scene_kind: str = setting("auto", "What the cameras see: forward (NDC where the layout "
                              "has depth bounds), 360 (unbounded: contracted space), object "
                              "(a box); auto: from the cameras, printed "
                              "(data/scene_kind.py).", choices=SCENE_KINDS)
    white_bkgd: bool = setting(True, "Blender: composite over white (else black); LLFF "
                               "scenes have no alpha.")
    downscale: int = setting(1, "Blender: area-downscale factor (2 = the original half_res).",
                             range="[1, 64]")
    testskip: int = setting(1, "Blender: keep every Nth val/test frame.", range="[1, 100000]")
    llff_factor: int = setting(8, "LLFF: read images_<factor>/.", range="[1, 64]")
    llffhold: int = setting(8, "LLFF: every Nth image is held out for test.",
                            range="[1, 100000]")
    spherify: bool = setting(False, "LLFF: a 360-degree capture.")
    ndc: bool = setting(True, "LLFF: normalized device coordinates (forward-facing scenes).")
    near: Optional[float] = setting(None, "Where every ray starts, in the scene's units (a "
                                    "360 capture's: the cameras within the unit cube); "
                                    "default: the layout's (0.2 for a 360 capture, "
                                    "mip-NeRF 360's; NDC starts at 0 and takes none).",
                                    range="(0, inf)")
    procedural_size: int = setting(64, "The embedded scene's image side in pixels.",
                                   range="[4, 2048]")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    netdepth: int = setting(8, "Layers of the coarse MLP.", range="[1, 64]", shapes="always")
    netwidth: int = setting(256, "Units per layer of the coarse MLP.", range="[1, 8192]",
                            shapes="always")
    netdepth_fine: int = setting(0, "Layers of the fine MLP (0: as many as the coarse one).",
                                 range="[0, 64]", shapes="fine")
    netwidth_fine: int = setting(0, "Units per layer of the fine MLP (0: as many as the "
                                 "coarse one).", range="[0, 8192]", shapes="fine")
    skips: Tuple[int, ...] = setting((4,), "Layers followed by the input skip (each in "
                                     "[0, 64]).", shapes="always")
    multires: int = setting(10, "Positional-encoding frequencies of points (log2 of the "
                            "highest).", range="[0, 24]", shapes="always")
    multires_views: int = setting(4, "Positional-encoding frequencies of view directions.",
                                  range="[0, 24]", shapes="always")
    use_viewdirs: bool = setting(True, "Condition colour on the view direction.",
                                 shapes="always")
    density_activation: str = setting("relu", "Activation giving sigma >= 0.",
                                      choices=DENSITY_ACTIVATIONS)
    raw_noise_std: Optional[float] = setting(
        None, "Noise on density logits in training (default: the scene kind's: 1 for a "
        "forward-facing scene, the reference's LLFF setting, else 0).", range="[0, 1000]")
    @property
    def fine_depth(self) -> int:
        return self.netdepth_fine or self.netdepth

    @property
    def fine_width(self) -> int:
        return self.netwidth_fine or self.netwidth


@dataclasses.dataclass(frozen=True)
class HashConfig:
    """The hash-grid field (fields/hash_field.py: Instant-NGP's encoding and tiny MLPs):
    its settings decide variables where either run's method builds it (shape group
    'hash')."""
    hash_levels: int = setting(16, "Hash field: levels.", range="[1, 32]", shapes="hash")
    hash_features: int = setting(2, "Hash field: features per level.", range="[1, 8]",
                                 shapes="hash")
    hash_log2_size: int = setting(15, "Hash field: log2 of the table entries per level "
                                  "(Adam updates the whole table every step: keep it small on "
                                  "a CPU).", range="[4, 24]", shapes="hash")
    hash_min_res: int = setting(16, "Hash field: the coarsest level's resolution.",
                                range="[2, 4096]", shapes="hash")
    hash_max_res: int = setting(0, "Hash field: the finest level's resolution (0: from "
                                "the scene, twice the pixels the box spans in the training "
                                "views, a power of 2, at least 512).",
                                range="[0, 65536]", shapes="hash")
    hash_hidden: int = setting(64, "Hash field: units of the tiny MLPs' hidden layers.",
                               range="[8, 1024]", shapes="hash")
    hash_release_steps: int = setting(0, "Hash field: release the levels coarse to fine over "
                                      "this many steps, a quarter of them from the start "
                                      "(Neuralangelo's; 0: all from the start).",
                                      range="[0, 1e9]", shapes="hash")
    hash_xla: bool = setting(True, "Hash field: compile its query with XLA (padded to a few "
                             "fixed sizes).")


@dataclasses.dataclass(frozen=True)
class ProposalConfig:
    """The proposal estimator (rendering/proposal.py; cheaper_prop): small density fields
    that sample each ray in rounds; shape group 'proposal'."""
    prop_samples: Optional[Tuple[int, ...]] = setting(
        None, "Proposal rounds: samples per ray of each round's network, first to last (the "
        "field then takes --n_samples; default: the scene kind's: 64, and 128,64 for a "
        "360 scene).", shapes="proposal")
    prop_levels: int = setting(5, "Proposal networks: hash levels.", range="[1, 32]",
                               shapes="proposal")
    prop_log2_size: int = setting(15, "Proposal networks: log2 of the table entries per "
                                  "level.", range="[4, 24]", shapes="proposal")
    prop_max_res: int = setting(128, "Proposal networks: the first one's finest level; "
                                "each later one's doubles it.", range="[2, 65536]",
                                shapes="proposal")
    prop_hidden: int = setting(16, "Proposal networks: units of the hidden layer.",
                               range="[1, 1024]", shapes="proposal")
    interlevel: float = setting(1.0, "Weight of the interlevel loss that trains the "
                                "proposal networks.", range="[0, 1e6]")
    prop_padding: float = setting(0.1, "Share of each round's samples spread evenly over "
                                  "the ray, whatever the histogram.", range="[0, 1]")
    prop_anneal_steps: int = setting(1000, "Steps over which the proposal histograms go "
                                     "from flat to their own (nerfacto's annealing).",
                                     range="[0, inf)")
