"""Training a small single-frame π0.5-style policy on the suite's expert demos.

Modules, one job each:
  configs     ``TrainConfig`` and the ``pi05_small`` model config
  normalize   per-dim action/state statistics (openpi ``norm_stats.json``) and their jnp apply
  data        demo frames in memory -> (Observation, normalized action chunk) batches
  optim       AdamW + warm-up/cosine schedule + gradient clipping
  state       ``TrainState`` (params, EMA params, optimizer state, step)
  step        the jitted train step (flow-matching loss, EMA update)
  checkpoint  orbax checkpoints with resume; the bfloat16 params export
  curves      the loss log and its plot
  loop        ``train(config)``: the whole job, what ``scripts/train.py`` runs
"""
