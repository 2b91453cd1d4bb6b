"""The default packaging scene's expert rollouts on MuJoCo C AND MJX, for checking that a change
to the scene's per-context machinery (the pillow size) leaves the default bit for bit.

Usage: PYTHONPATH=<checkout>/src python bench/packaging_identity.py OUT.npz <checkout>/configs
       [n_contexts] [gin bindings...]
``n_contexts`` (default 6) contexts (seed 7, configs/tasks/packaging.gin): the rest positions, the
model's geom and body positions, and per backend the settled start, the mocap positions and each
expert strategy's actions, final (released) particles, success and metrics. Only what every
checkout of the packaging task has is used, so two checkouts' files compare with np.array_equal
per key.

The default scene (pillow size range (1, 1)) builds no ScaledLattice. To run the scaled-model path
at the reference size, bind a range that rounds to 1 in float32 but is not (1, 1) in Python
(``diffdef_jax.sim.tasks.packaging.PackagingRanges.pillow_scale`` =
``((1.0, 1.0), (1.0, 1.000000001))``)
(every context then draws exactly (1, 1), the scene has a lattice and MJX batches the fields).
Measured at the per-context pillow size's commit: both runs equal the previous commit's file in
all 50 keys (6 contexts, C and MJX).
"""
import sys

import gin
import jax
import numpy as np

from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.experts import make_expert

cfgdir = sys.argv[2]
n = int(sys.argv[3]) if len(sys.argv) > 3 else 6
gin.parse_config_files_and_bindings([f"{cfgdir}/tasks/packaging.gin"], sys.argv[4:])
task = tasks.get("packaging")
scene = task.build(None)
expert = make_expert(task)
keys = jax.random.split(jax.random.key(7), n)
ctx32 = jax.vmap(task.sample_context)(keys)
rest = np.asarray(scene.rest_positions(jax.tree.map(np.asarray, ctx32), np))
out = {"rest": np.broadcast_to(rest, (n,) + rest.shape[-2:])}
for f in ("box_pos", "box_yaw", "goal_yaw"):
    out[f"ctx_{f}"] = np.asarray(getattr(ctx32, f))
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
    sim.close()
    print(backend, "done", flush=True)
out["geom_pos"] = np.asarray(scene.mj_model.geom_pos)
out["body_pos"] = np.asarray(scene.mj_model.body_pos)
np.savez(sys.argv[1], **out)
print("saved", sys.argv[1], {k: v.shape for k, v in out.items()})
