"""diffdef_jax.eval."""
