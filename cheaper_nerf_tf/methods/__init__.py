"""The methods a run can train, one object each (base.Method), registered by name.

    get(name) -> Method        the registered method (one-line ConfigError otherwise)
    names()                    every registered name
    register(method)           add one (a module that subclasses Method, imported here)
    resolve(cfg) -> Config     cfg with its method's defaults filled and checked
    config_of_record(d)        Config of a run's recorded config.json, in any version's
                               layout (legacy.py folds older records)

Built in: vanilla.py (NeRF), cheaper.py (Cheaper-NeRF: pooling and the density mask),
cheaper_occ.py (+ an occupancy grid), cheaper_hash.py (+ the hash-grid field),
cheaper_prop.py (that field sampled by proposal networks instead of the grid). Each
extends the one before and lists only what it changes. hooks.py holds the training
loop's hook contract and the hooks methods bring; optimizers.py their optimizers.
"""

from cheaper_nerf_tf.methods import (  # noqa: F401
    cheaper,
    cheaper_hash,
    cheaper_occ,
    cheaper_prop,
    vanilla,
)
from cheaper_nerf_tf.methods.base import (  # noqa: F401
    Method,
    get,
    names,
    register,
    render_config,
    resolve,
    shape_groups,
    unregister,
)
from cheaper_nerf_tf.methods.legacy import config_of_record, fold_record  # noqa: F401
