"""How a setting is declared and checked (config.py's sections use these): setting()
holds a field's default, help text, accepted range or choices and shape rule;
check_fields and check_range test values against them."""

from __future__ import annotations

import dataclasses
from typing import Any, Tuple

from cheaper_nerf_tf.errors import ConfigError

# how a setting decides a checkpoint's variables (the `shapes` of setting()):
#   always     its value fixes variables or shapes
#   presence   only whether it is > 0 does (n_importance: a fine network or none)
#   loss_scale as always, where either run is mixed_float16 (its loss scale is a variable)
#   fine       as always, where both runs have a fine network (0 means the coarse size)
#   a group    as always, where either run's method has that part (its shape_groups):
#              'grid' the occupancy grid, 'hash' the hash-grid field, 'proposal' the
#              proposal estimator's networks
SHAPE_GROUPS = ("grid", "hash", "proposal")
SHAPE_RULES = ("always", "presence", "loss_scale", "fine") + SHAPE_GROUPS


def setting(default, help: str, *, range: str = "", choices: Tuple[str, ...] = (),
            shapes: str = "") -> Any:
    """A config field with everything said about it: default, help text, the accepted
    range as an interval ('[' and ']' include the end, '(' and ')' exclude it; inf: no
    upper bound) or the allowed choices, and a SHAPE_RULES entry when it decides which
    variables a checkpoint holds."""
    if shapes and shapes not in SHAPE_RULES:
        raise ValueError(f"shapes={shapes!r} is not one of {SHAPE_RULES}")
    return dataclasses.field(default=default, metadata={
        "help": help, "range": range, "choices": tuple(choices), "shapes": shapes})


def check_fields(section) -> None:
    """Raise ConfigError where a field lies outside its range or choices (None: open)."""
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if value is not None and f.metadata.get("choices"):
            _choice(f.name, value, f.metadata["choices"])
        elif value is not None and f.metadata.get("range"):
            check_range(f.name, value, f.metadata["range"])


def check_range(name: str, value, spec: str) -> None:
    """Raise ConfigError unless value lies in spec (NaN never does); entry points check
    their own flags with it too."""
    lo_s, hi_s = (x.strip() for x in spec[1:-1].split(","))
    lo, hi = float(lo_s), float(hi_s)
    ok = ((value >= lo if spec[0] == "[" else value > lo) and
          (value <= hi if spec[-1] == "]" else value < hi))
    if not ok:  # also for NaN, which fails every comparison
        raise ConfigError(f"--{name}={value} is out of range: it must lie in {spec}")


def _choice(name: str, value: str, allowed: Tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"--{name}={value!r} is not one of {', '.join(allowed)}")
