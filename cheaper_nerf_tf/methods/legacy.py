"""Older runs' recorded settings as those runs used them.

A run's config.json holds what it resolved, in the layout of the version that wrote it.
fold_record gives such a record the present layout and the meaning it had, so an old run
resumes, evaluates and renders as it trained:
  - before the methods owned their defaults, cheaper_hash kept its own copies of three
    render settings, and vanilla's pool factor was implied;
  - before the methods owned the learning rate, cheaper_hash read hash_lrate and
    hash_weight_decay (the NeRF MLP methods: lrate, and no weight decay);
  - before the hash field had its own section, its settings sat in the model section.
"""

from __future__ import annotations

import dataclasses
from typing import Dict

from cheaper_nerf_tf import config as config_lib

# cheaper_hash's own copies of settings before methods owned their defaults
HASH_TWINS = {"hash_pool_factor": "pool_factor", "hash_occ_warmup": "occ_warmup",
              "hash_render_step": "render_step"}
HASH_TRAIN_TWINS = {"hash_lrate": "lrate", "hash_weight_decay": "weight_decay"}
HASH_FIELD = tuple(f.name for f in dataclasses.fields(config_lib.HashConfig))


def one_method_settings(render: Dict) -> Dict:
    """An older run's render settings as it used them (twins folded, vanilla unpooled)."""
    if "density_mask" in render:
        return render
    out = {k: v for k, v in render.items() if k not in HASH_TWINS}
    method = render.get("method")
    if method == "cheaper_hash":
        out.update({HASH_TWINS[k]: v for k, v in render.items() if k in HASH_TWINS})
        out["march_segments"] = out.get("march_segments") or 1
    if method == "vanilla":
        out["pool_factor"] = 1
    return out


def one_learning_rate(train: Dict, method: str) -> Dict:
    """An older run's train settings with the one lrate and weight_decay it used."""
    if not any(k in train for k in HASH_TRAIN_TWINS):
        return train
    out = {k: v for k, v in train.items() if k not in HASH_TRAIN_TWINS}
    if method == "cheaper_hash":
        out.update({HASH_TRAIN_TWINS[k]: v for k, v in train.items() if k in HASH_TRAIN_TWINS})
    else:
        out.setdefault("weight_decay", 0.0)
    return out


def fold_record(record: Dict) -> Dict:
    """A recorded config dict (sections data, model, render, train, ...) in the present
    layout; other keys pass through. Idempotent."""
    out = dict(record)
    render = one_method_settings(dict(out.get("render") or {}))
    method = render.get("method", "")
    model = dict(out.get("model") or {})
    moved = {k: model.pop(k) for k in HASH_FIELD if k in model}
    if moved:
        out["hash"] = {**moved, **(out.get("hash") or {})}
    out.update(model=model, render=render,
               train=one_learning_rate(dict(out.get("train") or {}), method))
    return out


def config_of_record(record: Dict) -> config_lib.Config:
    """Config.from_dict of a recorded config in any version's layout."""
    return config_lib.Config.from_dict(fold_record(record))
