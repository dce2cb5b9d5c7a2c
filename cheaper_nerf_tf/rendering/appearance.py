"""A per-photo colour transform for training on photos whose exposure and white balance
move between shots (phone captures): --appearance.

    rgb_i = rgb (I + A_i - mean(A)) + (b_i - mean(b))      A_i [3, 3], b_i [3] per photo

applied to the composited colour of each training ray, by the photo it came from, before
the photometric loss. The codes are centred (their mean is subtracted where they are
used), so the mean photo is the identity: the field learns the capture's mean look, and
a held-out photo, or any new view, renders with the mean code, which is the field alone
(nerfacto fits a latent per photo into its colour MLP and renders held-out photos with
one chosen; this is the affine part of that, applied after compositing: it needs no
change to the field's fused MLPs, and it is what exposure and white balance are). It
starts at the identity (zeros).
"""

from __future__ import annotations

import keras
import tensorflow as tf


class PhotoColour:
    """The codes of num_photos training photos (the batcher's image index), as Keras
    variables (the optimizer's kind; the run's checkpoint stores them with the fields')."""

    def __init__(self, num_photos: int):
        if num_photos < 1:
            raise ValueError(f"PhotoColour needs at least one photo, got {num_photos}")
        self.matrix = keras.Variable(tf.zeros([num_photos, 3, 3]), name="appearance_matrix")
        self.offset = keras.Variable(tf.zeros([num_photos, 3]), name="appearance_offset")

    @property
    def weights(self) -> list:
        return [self.matrix, self.offset]

    trainable_variables = weights

    @property
    def num_photos(self) -> int:
        return int(self.matrix.shape[0])

    def __call__(self, rgb: tf.Tensor, photo: tf.Tensor) -> tf.Tensor:
        """rgb [R, 3] of rays from photos photo [R] (int) -> [R, 3] in each one's colours."""
        a = self.matrix - tf.reduce_mean(self.matrix, 0)
        b = self.offset - tf.reduce_mean(self.offset, 0)
        rgb = tf.cast(rgb, tf.float32)
        photo = tf.cast(photo, tf.int32)
        return rgb + tf.einsum("rc,rcd->rd", rgb, tf.gather(a, photo)) + tf.gather(b, photo)


def apply_to_outputs(colour: PhotoColour, rendered, photo: tf.Tensor):
    """rendered (RayOutputs) with every pass's rgb in its photo's colours."""
    stages = {name: out._replace(rgb=colour(out.rgb, photo))
              for name, out in rendered.stages().items()}
    return rendered._replace(**stages)
