"""The 5 cm retraction scene's expert rollouts, for checking that a change leaves it bit for bit.

Usage: PYTHONPATH=<checkout>/src python bench/retraction_5cm_identity.py OUT.npz <checkout>/configs
       [gin bindings...]
Writes the settled start, the rest positions, both strategies' plans, final particles, success and
metrics for 6 contexts (seed 7) of configs/tasks/retraction.gin on MuJoCo C, and the reference
model's geom and body positions. Run it on two checkouts and compare the .npz files with
np.array_equal (the thickness law: bench/results/mode_average_gate_sizes_candidates.md).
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
print(scene.cfg)
sim = Simulator(scene, "c")
expert = make_expert(task)
keys = jax.random.split(jax.random.key(7), 6)
ctx = jax.tree.map(lambda x: np.asarray(x, np.float64), jax.vmap(task.sample_context)(keys))
start = sim.reset(ctx)
out = {"start": np.asarray(start.particles), "rest": np.asarray(scene.rest_positions(ctx, np))}
for k in range(expert.num_strategies):
    r = expert(sim, start, k)
    out[f"p{k}"] = np.asarray(r.final.particles)
    out[f"a{k}"] = np.asarray(r.actions)
    out[f"s{k}"] = np.asarray(r.success)
    for m, v in r.metrics.items():
        out[f"m{k}_{m}"] = np.asarray(v)
m0 = scene.mj_model
out["geom_pos"] = np.asarray(m0.geom_pos)
out["body_pos"] = np.asarray(m0.body_pos)
np.savez(sys.argv[1], **out)
print("saved", sys.argv[1], {k: v.shape for k, v in out.items()})
