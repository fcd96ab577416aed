"""TempoFit: a training-free layer-wise temporal KV memory, as pure functions over KVMemory.

  state.py      KVMemory, init / write (FIFO ring) / reset(done_mask)
  retrieval.py  alibi_slopes, fgtb_bias, kk_retrieve, qk_retrieve
  injection.py  residual_load (norm-preserving or plain), concat_context
  hook.py       TempoFitHook: the KVHook the prefix pass calls at the memory layers
"""

from tempofit_jax.memory.injection import concat_context, injection_mask, residual_load
from tempofit_jax.memory.retrieval import alibi_slopes, fgtb_bias, kk_retrieve, qk_retrieve, retrieval_weights
from tempofit_jax.memory.state import KVMemory, init, reset, write

__all__ = [
    "KVMemory", "init", "write", "reset",
    "alibi_slopes", "fgtb_bias", "kk_retrieve", "qk_retrieve", "retrieval_weights",
    "residual_load", "concat_context", "injection_mask",
]
