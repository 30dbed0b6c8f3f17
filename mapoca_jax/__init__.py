"""mapoca-jax: MA-POCA and its baselines, end to end in JAX."""

__version__ = "0.1.0"
