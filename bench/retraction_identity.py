"""The default retraction scene's expert rollouts on MuJoCo C AND MJX, for checking that a change
to the scene's per-context machinery (tissue size, tissue pose) leaves the default bit for bit.

Usage: PYTHONPATH=<checkout>/src python bench/retraction_identity.py OUT.npz <checkout>/configs
       [gin bindings...]
6 contexts (seed 7, configs/tasks/retraction.gin): the rest positions, the model's geom and body
positions, and per backend the settled start, the mocap positions and each expert strategy's
actions, final particles, success and metrics. Compare two checkouts' files with np.array_equal
per key.
"""
import sys

import gin
import jax
import numpy as np

from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.experts import make_expert

cfgdir = sys.argv[2]
gin.parse_config_files_and_bindings([f"{cfgdir}/tasks/retraction.gin"], sys.argv[3:])
task = tasks.get("retraction")
scene = task.build(None)
expert = make_expert(task)
keys = jax.random.split(jax.random.key(7), 6)
ctx32 = jax.vmap(task.sample_context)(keys)
out = {"rest": np.asarray(scene.rest_positions(jax.tree.map(np.asarray, ctx32), np))}
for backend in ("c", "mjx"):
    sim = Simulator(scene, backend)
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
    print(backend, "done", flush=True)
out["geom_pos"] = np.asarray(scene.mj_model.geom_pos)
out["body_pos"] = np.asarray(scene.mj_model.body_pos)
np.savez(sys.argv[1], **out)
print("saved", sys.argv[1], {k: v.shape for k, v in out.items()})
