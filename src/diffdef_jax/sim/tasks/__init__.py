"""diffdef_jax.sim.tasks."""
