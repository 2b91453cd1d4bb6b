"""diffdef_jax.diffusion."""
