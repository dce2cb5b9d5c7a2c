"""vanilla NeRF: every sample through the MLP, composited as it is (Method's defaults)."""

from cheaper_nerf_tf.methods.base import Method, register


class VanillaNeRF(Method):
    """NeRF (Mildenhall et al. 2020): pool factor 1, no density mask, no grid."""

    name = "vanilla"


register(VanillaNeRF())
