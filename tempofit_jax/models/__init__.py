"""The frozen π0 / π0.5 model: SigLIP (siglip.py), the multi-expert Gemma decoder with the
memory hook (gemma.py) and the policy functions (pi0.py). Nothing here imports the memory."""

from tempofit_jax.models.gemma import HookResult, KVHook
from tempofit_jax.models.pi0 import (
    Observation, PrefixCache, PrefixOutputs, SuffixOutputs, Trajectory, cast_params, compute_loss,
    draw_loss_noise_time, embed_prefix, embed_suffix, flow_matching_targets, forward_uncached, init_params, loss_terms,
    loss_terms_from_draws, make_attn_mask, param_shapes, prefix_forward, prefix_pass, sample_actions,
    sample_from_cache, suffix_forward, validate_observation, velocity,
)

__all__ = [
    "HookResult", "KVHook", "Observation", "PrefixCache", "PrefixOutputs", "SuffixOutputs", "Trajectory",
    "init_params", "param_shapes", "cast_params", "validate_observation", "make_attn_mask",
    "embed_prefix", "embed_suffix", "prefix_pass", "suffix_forward", "velocity",
    "prefix_forward", "sample_from_cache", "sample_actions", "forward_uncached", "draw_loss_noise_time",
    "flow_matching_targets", "loss_terms_from_draws", "loss_terms", "compute_loss",
]
