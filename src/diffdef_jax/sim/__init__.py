"""diffdef_jax.sim."""
