"""diffdef_jax.data."""
