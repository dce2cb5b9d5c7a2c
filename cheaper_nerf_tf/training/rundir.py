"""The files of a run directory besides checkpoints: config.json, written atomically,
and the check that a resumed run's settings fit the checkpoint it resumes.

    runs/<scene>-<method>/
      config.json        the resolved Config (+ device, scene summary) of the last start
      checkpoints/       checkpoints.CheckpointStore
      train.lock         runlock.RunLock (held while a trainer writes here)
      events.out.tfevents.*, final_views/, eval_<split>/, render_<step>/
"""

from __future__ import annotations

import json
import os
from typing import Callable, Dict

from cheaper_nerf_tf.errors import ConfigError, RunDirError
from cheaper_nerf_tf.training import checkpoints

CONFIG_FILE = "config.json"


def default_run_dir(scene: str, method: str) -> str:
    return os.path.join("runs", f"{scene}-{method}")


def write_config(run_dir: str, resolved: Dict) -> None:
    """Write resolved as <run_dir>/config.json (a temporary file, then a rename)."""
    path = os.path.join(run_dir, CONFIG_FILE)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        os.makedirs(run_dir, exist_ok=True)
        with open(tmp, "w") as f:
            json.dump(resolved, f, indent=2, sort_keys=True)
        os.replace(tmp, path)
    except OSError as e:
        raise RunDirError(f"cannot write {path} ({e.strerror or e}): choose a writable "
                          "--run_dir, or free disk space") from None


# settings whose open value (None) the scene kind fills, added after runs were recorded
# without them: the value those runs trained with (a shape setting, or a loss term that
# would change an older run's training on resume)
ADDED_SETTINGS = {("train", "appearance"): False, ("train", "empty_near"): 0.0}


def recorded_open_settings(run_dir: str, config) -> Dict[str, Dict]:
    """{section: {name: value}} for the ADDED_SETTINGS that config leaves open, from the
    run folder's config.json where the folder has a checkpoint to resume (and config is
    not --fresh): what the run recorded, or, absent from an older record, what it trained
    with. So a run resumes, evaluates and renders as it trained when a kind's default
    changes later; a value typed on the command line is left to check_settings."""
    path = os.path.join(run_dir, CONFIG_FILE)
    if config.train.fresh or not os.path.isfile(path) or not os.path.isfile(
            os.path.join(run_dir, "checkpoints", "checkpoint")):
        return {}
    try:
        with open(path) as f:
            saved = json.load(f)
    except (OSError, ValueError):
        return {}  # check_settings says so where it matters
    out: Dict[str, Dict] = {}
    for (section, name), before in ADDED_SETTINGS.items():
        if getattr(getattr(config, section), name) is None:
            value = (saved.get(section) or {}).get(name, before)
            out.setdefault(section, {})[name] = value
    return out


def check_settings(run_dir: str, current: Dict, log: Callable[[str], None]) -> None:
    """Raise ConfigError when <run_dir>/config.json records settings that give other
    variables than the config dict `current` (call it only where a checkpoint exists)."""
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        return
    try:
        with open(path) as f:
            saved = json.load(f)
        if not isinstance(saved, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        log(f"cannot read {path} ({e}): the settings check is skipped")
        return
    diff = checkpoints.settings_mismatch(saved, current)
    if diff:
        raise ConfigError(
            f"{run_dir} was trained with other settings: {', '.join(diff)}; its checkpoint "
            "cannot hold these: pass the run's own flags again (see its config.json), or "
            "train into another --run_dir (or --fresh to start this one over)")
