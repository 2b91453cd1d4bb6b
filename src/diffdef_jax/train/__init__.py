"""Generic training infrastructure: train state + jitted step, loop, orbax checkpoints, logs.

Public entry points: :func:`diffdef_jax.train.loop.train` and
:func:`diffdef_jax.train.checkpoint.load_model`.
"""
