"""Cheaper-NeRF and vanilla NeRF in TensorFlow 2 / Keras 3.

The packages, lowest layer first (a module imports only its own package and lower
layers; tests/test_layout.py checks it):

    config, errors   the typed Config (every setting declared once) and one-line errors
    fields/          what the renderer queries (base.py: the Field contract): pooling,
                     encodings, the NeRF field, the hash field
    rendering/       the render math: rays, sampling, compositing, occupancy, marching;
                     samplers (the protocol: stratified, coarse-to-fine), estimators
                     (the grid's samplers), proposal (the proposal rounds), samples
                     (what a pass evaluates), pipeline (one batch of rays), images
    data/            scene loaders and the training-ray batcher
    evaluation/      metrics and the scoring of a split
    export/, capture/  mesh export; structure from motion for your photos
    methods/         one object per method: its defaults, fields, sampler, losses,
                     optimizer, hooks
    training/        a run (fields, sampler, checkpoints), the trainer, its loop's hooks,
                     the compiled step, precision, the run folder
    cli/             flags and the thin entry points (the only code that reads them)
"""

__version__ = "0.1.0"
