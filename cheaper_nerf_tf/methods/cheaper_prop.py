"""cheaper_prop: cheaper_hash's field sampled by the proposal estimator of mip-NeRF 360
and nerfacto (rendering/proposal.py) instead of an occupancy grid.

On a forward-facing capture the grid keeps a third of the NDC box, so samples along the
grid fall mostly in occupied but transparent space; the proposal networks learn where
each ray's weight is and place the field's --n_samples there. Pooling (--pool_factor)
applies to those samples as to any: k consecutive intervals make one MLP point.
"""

from __future__ import annotations

from typing import Dict, List

import tensorflow as tf

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.fields.proposal_field import ProposalDensity
from cheaper_nerf_tf.methods import hooks
from cheaper_nerf_tf.methods.base import register
from cheaper_nerf_tf.methods.cheaper_hash import CheaperHash, contraction_of, field_box
from cheaper_nerf_tf.methods.kinds import BOUNDED
from cheaper_nerf_tf.rendering.proposal import ProposalSampler


class CheaperProp(CheaperHash):
    """The hash field on --n_samples intervals per ray from --prop_samples proposal
    rounds, one small density network each (fields/proposal_field.py), trained by the
    interlevel loss; rays clipped to the scene box (a bounded scene), or the fields on
    contracted points with nerfacto's spacing (a 360 one); no grid, no refresh."""

    name = "cheaper_prop"
    defaults = {"render_step": 0.0, "occ_warmup": 0, "march_segments": 1}
    grid = False
    unbounded = True
    shape_groups = frozenset({"hash", "proposal"})

    def build_sampler(self, cfg: Config, scene, box, step) -> ProposalSampler:
        """--prop_samples rounds, one ProposalDensity each over box [2, 3] (each round's
        finest level twice the last's), annealed over --prop_anneal_steps of `step`."""
        p = cfg.proposal
        rounds = p.prop_samples or BOUNDED["proposal"]["prop_samples"]
        nets = [ProposalDensity(field_box(cfg, box), p.prop_levels, p.prop_log2_size,
                                max_res=p.prop_max_res * 2 ** i, hidden=p.prop_hidden,
                                kernel=cfg.render.kernels, contraction=contraction_of(cfg),
                                name=f"proposal_{i}").build_for()
                for i in range(len(rounds))]
        spacing = "linear" if cfg.render.spacing == "auto" else cfg.render.spacing
        return ProposalSampler(nets, rounds, n_samples=cfg.render.n_samples,
                               padding=p.prop_padding, anneal_steps=p.prop_anneal_steps,
                               step=step, spacing=spacing,
                               near_scaling=bool(cfg.render.near_scaling),
                               near_reach=cfg.render.near_scaling_reach)

    def losses(self, cfg: Config, rendered, target: tf.Tensor) -> Dict[str, tf.Tensor]:
        """The hash field's terms, then the proposal networks' interlevel loss weighted by
        --interlevel (it trains them alone: the field's weights are held constant)."""
        out = super().losses(cfg, rendered, target)
        if cfg.proposal.interlevel > 0 and rendered.terms:
            out["interlevel"] = cfg.proposal.interlevel * tf.reduce_mean(
                rendered.terms["interlevel"])
        return out

    def hooks(self, trainer) -> List[hooks.Hook]:
        return self.field_hooks(trainer)  # no grid to refresh

register(CheaperProp())
