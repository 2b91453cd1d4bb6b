"""diffdef_jax.models."""
