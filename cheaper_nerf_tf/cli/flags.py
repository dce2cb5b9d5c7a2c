"""The absl flags of every Config setting, generated from its declaration (config.py), and
the one function that turns parsed flags into a Config.

Per-scene flagfiles (experiments/configs/<scene>.flags) set some of these; flags given
on the command line after --flagfile override the file.
"""

from __future__ import annotations

import os
import typing

from absl import flags

from cheaper_nerf_tf import config as config_lib
from cheaper_nerf_tf.errors import ConfigError


def _kind(section: str, field) -> str:
    """The absl DEFINE_<kind> of a setting, from its type and choices."""
    hint = typing.get_type_hints(config_lib.SECTIONS[section])[field.name]
    if field.metadata["choices"]:
        return "enum"
    if typing.get_origin(hint) is tuple:
        return "list"
    return {bool: "bool", int: "integer", float: "float", str: "string"}[hint]


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Define one flag per setting in flag_values (idempotent, so entry points can share
    them): its name, default and help are the setting's own."""
    if "max_steps" in flag_values:
        return
    for section, f in config_lib.settings():
        kind, help_text = _kind(section, f), f.metadata["help"]
        if kind == "enum":
            flags.DEFINE_enum(f.name, f.default, list(f.metadata["choices"]), help_text,
                              flag_values=flag_values)
        elif kind == "list":
            flags.DEFINE_list(f.name, [str(x) for x in f.default], help_text,
                              flag_values=flag_values)
        else:
            getattr(flags, f"DEFINE_{kind}")(f.name, f.default, help_text,
                                             flag_values=flag_values)


def _value(section: str, field, value):
    """A parsed flag's value as the setting's type (lists become tuples of numbers)."""
    hint = typing.get_type_hints(config_lib.SECTIONS[section])[field.name]
    if typing.get_origin(hint) is not tuple:
        return value
    item = typing.get_args(hint)[0]
    try:
        return tuple(item(x) for x in value)
    except ValueError:
        raise ConfigError(f"--{field.name}={','.join(value)} must be a comma-separated list "
                          f"of {'integers' if item is int else 'numbers'}") from None


def config_from_flags(values: flags.FlagValues = flags.FLAGS) -> config_lib.Config:
    """Build the typed Config from parsed flags (the only place that reads them)."""
    sections = {name: {} for name in config_lib.SECTIONS}
    for section, f in config_lib.settings():
        sections[section][f.name] = _value(section, f, values[f.name].value)
    return config_lib.Config(**{name: cls(**sections[name])
                                for name, cls in config_lib.SECTIONS.items()}).validate()


def config_from_flagfile(path: str, overrides=()) -> config_lib.Config:
    """The Config a scene's flagfile gives, with `--name=value` overrides applied after it
    (as on the command line). Parses into a private FlagValues: global flags are untouched."""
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
