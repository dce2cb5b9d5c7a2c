"""Cheaper-NeRF: every 4 consecutive samples pooled into one MLP point, and samples whose
density is 0 dropped before compositing."""

from cheaper_nerf_tf.methods.base import register
from cheaper_nerf_tf.methods.vanilla import VanillaNeRF


class CheaperNeRF(VanillaNeRF):
    """The paper's two changes to NeRF: the pooled-point embedding (--pool_factor) and the
    density mask (--density_mask, --mask_threshold)."""

    name = "cheaper"
    defaults = {"pool_factor": 4, "density_mask": True}


register(CheaperNeRF())
