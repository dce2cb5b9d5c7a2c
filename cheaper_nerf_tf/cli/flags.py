"""The absl flags of every Config setting, generated from its declaration (config.py), and
the one function that turns parsed flags into a resolved Config (methods.resolve: the
method's defaults filled where no flag set them).

Per-scene flagfiles (experiments/configs/<scene>.flags) set some of these; flags given
on the command line after --flagfile override the file.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing

from absl import flags

from cheaper_nerf_tf import config as config_lib
from cheaper_nerf_tf.errors import ConfigError


def _hint(section, field):
    """A setting's type, Optional[X] read as X (None: the method's default); section: a
    Config section's name or a settings dataclass."""
    cls = config_lib.SECTIONS[section] if isinstance(section, str) else section
    hint = typing.get_type_hints(cls)[field.name]
    if typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    return hint


def _kind(section, field) -> str:
    """The absl DEFINE_<kind> of a setting, from its type and choices."""
    hint = _hint(section, field)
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
        _define(section, f, flag_values)


def define_setting(name: str, flag_values: flags.FlagValues = flags.FLAGS, **override) -> None:
    """The flag of one Config setting alone (for a tool that runs several configs), its
    declaration's help and choices; override: default= where the tool needs another,
    said in its help."""
    section, f = next((s, f) for s, f in config_lib.settings() if f.name == name)
    if "default" in override:
        f = types.SimpleNamespace(name=f.name, default=override["default"], metadata={
            **f.metadata, "help": f.metadata["help"] + f" (here: {override['default']})"})
    _define(section, f, flag_values)


def define_section(cls, flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Define the flags of a settings dataclass (cli/settings.py), as define_flags does
    Config's (idempotent)."""
    for f in dataclasses.fields(cls):
        if f.name not in flag_values:
            _define(cls, f, flag_values)


def section_from_flags(cls, values: flags.FlagValues = flags.FLAGS):
    """The settings dataclass cls from parsed flags, its ranges and choices checked."""
    section = cls(**{f.name: _value(cls, f, values[f.name].value)
                     for f in dataclasses.fields(cls)})
    config_lib.check_fields(section)
    return section


def _define(section, f, flag_values: flags.FlagValues) -> None:
    """The one flag of setting f: its name, default and help are the setting's own."""
    kind, help_text = _kind(section, f), f.metadata["help"]
    if kind == "enum":
        flags.DEFINE_enum(f.name, f.default, list(f.metadata["choices"]), help_text,
                          flag_values=flag_values)
    elif kind == "list":
        flags.DEFINE_list(f.name, None if f.default is None else [str(x) for x in f.default],
                          help_text, flag_values=flag_values)
    else:
        getattr(flags, f"DEFINE_{kind}")(f.name, f.default, help_text, flag_values=flag_values)


def _value(section, field, value):
    """A parsed flag's value as the setting's type (lists become tuples of numbers)."""
    hint = _hint(section, field)
    if typing.get_origin(hint) is not tuple or value is None:
        return value
    item = typing.get_args(hint)[0]
    try:
        return tuple(item(x) for x in value)
    except ValueError:
        raise ConfigError(f"--{field.name}={','.join(value)} must be a comma-separated list "
                          f"of {'integers' if item is int else 'numbers'}") from None


def config_from_flags(values: flags.FlagValues = flags.FLAGS) -> config_lib.Config:
    """Build the typed Config from parsed flags (the only place that reads them), its
    method's defaults filled and every check made."""
    from cheaper_nerf_tf import methods  # TensorFlow: not for the entry points without a run

    sections = {name: {} for name in config_lib.SECTIONS}
    for section, f in config_lib.settings():
        sections[section][f.name] = _value(section, f, values[f.name].value)
    return methods.resolve(config_lib.Config(**{name: cls(**sections[name])
                                                for name, cls in config_lib.SECTIONS.items()}))


def setup_from_flags(log, values: flags.FlagValues = flags.FLAGS):
    """The entry points' RunSetup (training/setup.py): config_from_flags, resolved for this
    machine and the scene before anything is built, its auto choices said through log."""
    from cheaper_nerf_tf.training import setup  # TensorFlow, as above

    return setup.resolve(config_from_flags(values), log=log)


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
