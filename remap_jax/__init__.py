"""remap-jax: ReMAP (Knowledge Reutilization in Meta-RL) as pure JAX programs."""

__version__ = "0.1.0"
