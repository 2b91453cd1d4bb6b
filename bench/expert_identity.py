"""A task's default scene: expert rollouts on MuJoCo C AND MJX, for checking that a change to the
scene's per-context machinery (tissue size and pose, pillow size) leaves the default bit for bit.

Usage: PYTHONPATH=<checkout>/src python bench/expert_identity.py TASK OUT.npz <checkout>/configs
       [n_contexts] [gin bindings...]
``n_contexts`` (default 6) contexts (seed 7, configs/tasks/TASK.gin): the contexts' fields, the
rest positions, the model's geom and body positions, and per backend the settled start, the
mocap positions and each expert strategy's actions, final particles, success and metrics.
Compare two checkouts' files with np.array_equal per key they share (a checkout from before a
context field was added lacks that field's ``ctx_`` key).

Packaging's default scene (pillow size range (1, 1)) builds no ScaledLattice. To run the
scaled-model path at the reference size, bind a range that rounds to 1 in float32 but is not
(1, 1) in Python (``diffdef_jax.sim.tasks.packaging.PackagingRanges.pillow_scale =
((1.0, 1.0), (1.0, 1.000000001))``): every context then draws exactly (1, 1), the scene has a
lattice and MJX batches the fields. Measured at the per-context pillow size's commit: both runs
equal the previous commit's file in all 50 keys (6 contexts, C and MJX). Retraction: with the
zero pose, 29 arrays bit-identical before and after the tissue-pose code.
"""
import dataclasses
import sys

import gin
import jax
import numpy as np

from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.experts import make_expert

name, path, cfgdir = sys.argv[1:4]
n = int(sys.argv[4]) if len(sys.argv) > 4 else 6
gin.parse_config_files_and_bindings([f"{cfgdir}/tasks/{name}.gin"], sys.argv[5:])
task = tasks.get(name)
scene = task.build(None)
expert = make_expert(task)
ctx32 = jax.vmap(task.sample_context)(jax.random.split(jax.random.key(7), n))
rest = np.asarray(scene.rest_positions(jax.tree.map(np.asarray, ctx32), np))
out = {"rest": np.broadcast_to(rest, (n,) + rest.shape[-2:])}
for f in dataclasses.fields(ctx32):
    out[f"ctx_{f.name}"] = np.asarray(getattr(ctx32, f.name))
for backend in ("c", "mjx"):
    sim = Simulator(scene, backend)
    try:
        ctx = jax.tree.map(lambda x: np.asarray(x, np.float64), ctx32) if backend == "c" else ctx32
        start = jax.tree.map(np.asarray, sim.reset(ctx))
        out[f"{backend}_start"] = np.asarray(start.particles)
        out[f"{backend}_mocap"] = np.asarray(start.mocap_pos)
        for k in range(expert.num_strategies):
            r = expert(sim, start, k)
            out[f"{backend}_p{k}"] = np.asarray(r.final.particles)
            out[f"{backend}_a{k}"] = np.asarray(r.actions)
            out[f"{backend}_s{k}"] = np.asarray(r.success)
            for m, v in r.metrics.items():
                out[f"{backend}_m{k}_{m}"] = np.asarray(v)
    finally:
        sim.close()
    print(backend, "done", flush=True)
out["geom_pos"] = np.asarray(scene.mj_model.geom_pos)
out["body_pos"] = np.asarray(scene.mj_model.body_pos)
np.savez(path, **out)
print("saved", path, {k: v.shape for k, v in out.items()})
