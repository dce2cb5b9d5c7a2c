"""Older runs' recorded settings as those runs used them (Config.from_dict reads them).

A run's config.json holds what it resolved. Before the methods owned their defaults
(cheaper_nerf_tf/methods), cheaper_hash kept its own copies of three render settings and
vanilla's pool factor was implied; this fold gives such a record the meaning it had, so
an old run resumes, evaluates and renders as it trained. The only module outside
methods/ that names methods: it reads what older versions wrote.
"""

from __future__ import annotations

# cheaper_hash's own copies of settings before methods owned their defaults (older runs)
HASH_TWINS = {"hash_pool_factor": "pool_factor", "hash_occ_warmup": "occ_warmup",
              "hash_render_step": "render_step"}


def one_method_settings(render: dict) -> dict:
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
