"""Data parallelism over a 1-D device mesh with ``jax.sharding`` (GSPMD), one code path for any
number of devices.

* :func:`make_mesh` builds a ``Mesh`` with one axis (``"data"``) over the given devices (default:
  all of ``jax.devices()``). :func:`shard_batch` places a pytree with its leading axis split over
  that axis (``NamedSharding(mesh, P("data"))``); :func:`replicate` places a full copy on every
  device (``NamedSharding(mesh, P())``).
* Training (``diffdef_jax.train.state.make_train_step(..., mesh=mesh)`` and
  ``diffdef_jax.train.loop.train(..., mesh=mesh)``): the dataset, parameters and optimiser state
  are replicated, the batch drawn inside the jitted step is constrained to ``P("data")`` with
  ``jax.lax.with_sharding_constraint``, and XLA partitions the step and inserts the gradient
  all-reduce. The maths is the single-device step's (global batch, global BatchNorm statistics),
  so results agree with the unsharded run up to float reduction order.
* Simulation: :func:`sharded_rollout` splits the environment axis of ``env.rollout`` over the
  devices with ``jax.shard_map`` (each device runs the ``vmap``-ed MJX rollout on its share),
  padding the batch to a multiple of the device count and removing the padding afterwards.

Multi-host (several processes, e.g. one per GPU host): call ``jax.distributed.initialize()``
once at start-up in every process, before any other JAX call (on SLURM / Open MPI / TPU pods it
finds the coordinator itself; otherwise pass ``coordinator_address="host0:1234",
num_processes=N, process_id=i``). Afterwards ``jax.devices()`` lists the devices of ALL
processes, so ``make_mesh()`` spans every host and the same jitted step runs unchanged (SPMD):
each process executes it on its local devices and XLA's collectives cross hosts. Global arrays
must then be assembled from per-process pieces, e.g. with
``jax.make_array_from_process_local_data(NamedSharding(mesh, P("data")), local_rows)``;
:func:`shard_batch` / :func:`replicate` use ``jax.device_put`` and so assume every process holds
the full host value (true for the replicated dataset and state, which every process builds
identically from the same seed). Only process 0 (``jax.process_index() == 0``) should write logs;
orbax checkpointing is already multi-process aware.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import gin
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from diffdef_jax.sim import env
from diffdef_jax.sim.scene import Scene

__all__ = ["make_mesh", "data_sharding", "replicated", "shard_batch", "replicate",
           "pad_batch", "sharded_rollout"]


@gin.configurable(module="diffdef_jax.parallel")
def make_mesh(devices: Sequence[jax.Device] | int | None = None, axis: str = "data") -> Mesh:
    """A 1-D ``Mesh`` named ``axis`` over ``devices`` (default all of ``jax.devices()``; an int
    ``n`` takes the first ``n``)."""
    all_devs = jax.devices()
    if devices is None:
        devs = all_devs
    elif isinstance(devices, int):
        if not 1 <= devices <= len(all_devs):
            raise ValueError(f"devices: asked for {devices}, {len(all_devs)} available")
        devs = all_devs[:devices]
    else:
        devs = list(devices)
        if not devs:
            raise ValueError("devices: empty list")
        if len(set(devs)) != len(devs):
            raise ValueError("devices: duplicate device in list")
    if not isinstance(axis, str) or not axis:
        raise ValueError(f"axis must be a non-empty string, got {axis!r}")
    return Mesh(np.asarray(devs, dtype=object), (axis,))


def _axis(mesh: Mesh) -> str:
    if not isinstance(mesh, Mesh) or len(mesh.axis_names) != 1:
        raise ValueError(f"expected a 1-D jax.sharding.Mesh, got {mesh!r}")
    return mesh.axis_names[0]


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh's (only) axis: ``NamedSharding(mesh, P(axis))``."""
    return NamedSharding(mesh, P(_axis(mesh)))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of ``mesh``: ``NamedSharding(mesh, P())``."""
    _axis(mesh)
    return NamedSharding(mesh, P())


def shard_batch(x, mesh: Mesh):
    """``x`` (a pytree of arrays) with every leaf's leading axis split over ``mesh``.

    ValueError if a leaf is a scalar or its leading size is not a multiple of the device count
    (use :func:`pad_batch` first)."""
    n = mesh.size
    for leaf in jax.tree.leaves(x):
        shape = np.shape(leaf)
        if not shape or shape[0] % n:
            raise ValueError(f"shard_batch: leading size of shape {shape} is not a multiple of "
                             f"the {n} devices")
    return jax.device_put(x, data_sharding(mesh))


def replicate(x, mesh: Mesh):
    """``x`` (a pytree of arrays) copied onto every device of ``mesh``."""
    return jax.device_put(x, replicated(mesh))


def pad_batch(x, multiple: int):
    """``(x_padded, n)``: every leaf's leading axis (common size ``n``) padded to a multiple of
    ``multiple`` by repeating its last row (a valid environment / example, so no NaN traps)."""
    leaves = jax.tree.leaves(x)
    sizes = {int(np.shape(a)[0]) if np.ndim(a) else -1 for a in leaves}
    if len(sizes) != 1 or min(sizes) < 1:
        raise ValueError(f"pad_batch: leaves need one common non-zero leading size, got {sizes}")
    n = sizes.pop()
    pad = -n % multiple
    if pad == 0:
        return x, n

    def f(a):
        a = jnp.asarray(a)
        return jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)

    return jax.tree.map(f, x), n


@functools.cache
def _sharded_rollout_fn(scene: Scene, mesh: Mesh):
    spec = P(_axis(mesh))
    per_device = jax.vmap(functools.partial(env.rollout_pure, scene))
    # check_vma=False: MJX's internal scans build carries from constants, which the
    # varying-manual-axes checker rejects; the body has no collectives, so nothing to check.
    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=(spec, spec),
                                 out_specs=spec, check_vma=False))


def sharded_rollout(scene: Scene, state: env.State, actions, mesh: Mesh):
    """``env.rollout`` of a BATCHED state ``(B, ...)`` with ``actions (B, A, G, 6)``, the env axis
    split over ``mesh``'s devices (``jax.shard_map`` of the vmapped MJX rollout).

    ``B`` is padded to a multiple of the device count by repeating the last environment; the
    returned ``(State, RolloutOutputs)`` have the padding removed and stay sharded on the mesh
    when ``B`` divides evenly (otherwise the slicing leaves XLA's choice of placement).
    """
    if not isinstance(state, env.State):
        raise ValueError(f"expected an env State, got {type(state).__name__}")
    bs = env.state_batch_shape(state)
    if len(bs) != 1:
        raise ValueError(f"sharded_rollout needs a batched state (B, nq), got qpos shape "
                         f"{np.shape(state.qpos)}")
    if np.shape(state.qpos)[-1] != scene.mj_model.nq:
        raise ValueError(f"state.qpos shape {np.shape(state.qpos)} does not fit this scene")
    a = env.validate_actions(scene, actions, bs, seq=True)
    (state_p, a_p), n = pad_batch((state, jnp.asarray(a)), mesh.size)
    state_p, a_p = shard_batch((state_p, a_p), mesh)
    out = _sharded_rollout_fn(scene, mesh)(state_p, a_p)
    if state_p.qpos.shape[0] != n:
        out = jax.tree.map(lambda x: x[:n], out)
    return out
