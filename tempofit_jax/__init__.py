"""tempofit-jax: π0 / π0.5 in JAX/Flax with TempoFit temporal KV memory."""

__version__ = "0.1.0"
