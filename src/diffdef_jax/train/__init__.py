"""diffdef_jax.train."""
