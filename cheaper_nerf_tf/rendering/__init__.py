"""The method's math: rays, sampling, compositing (pure tensor functions), the occupancy
grid (a tf.Module holding its own state), grid-following marching, the pipeline of one
batch of rays, whole images. Nothing here knows of Keras layers, flags or training."""
