"""Sweeps over several devices and several hosts: a mesh over the scenario axis.

Each device runs its slice of a chunk on its own (no communication inside the time loop).
Under `jax.distributed` the default mesh spans every process: each fills its own devices'
shards from the same host arrays and every process gets the whole result.
"""

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def mesh_of(devices):
    """A 1-D mesh `("scenarios",)` over `devices` (default `jax.devices()`); `None` for the
    default device alone; the device itself when `devices` names one."""
    if devices is not None and len(list(devices)) == 1:
        return list(devices)[0]
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) <= 1:
        return None
    return Mesh(np.asarray(devices), ("scenarios",))


def _is_mesh(mesh) -> bool:
    return isinstance(mesh, Mesh)


def spans_processes(mesh) -> bool:
    return _is_mesh(mesh) and any(d.process_index != jax.process_index() for d in mesh.devices.flat)


def size_of(mesh) -> int:
    """Devices a chunk is split over."""
    return mesh.size if _is_mesh(mesh) else 1


def sharded(fn, mesh):
    """`fn` on each device's slice of the leading (scenario) axis."""
    if not _is_mesh(mesh):
        return fn
    return jax.shard_map(fn, mesh=mesh, in_specs=PartitionSpec("scenarios"), out_specs=PartitionSpec("scenarios"),
                         check_vma=False)


def put(tree, mesh):
    """Place a chunk's arrays on the mesh, split along the scenario axis (or on the one device)."""
    if mesh is None:
        return tree
    if not _is_mesh(mesh):  # one named device: the computation follows its inputs there
        return jax.tree.map(lambda x: jax.device_put(x, mesh) if not isinstance(x, jax.core.Tracer) else x, tree)
    sharding = NamedSharding(mesh, PartitionSpec("scenarios"))
    if spans_processes(mesh):
        # Every process holds the whole chunk (the same host arrays); each fills its own
        # devices' shards of the global array.
        return jax.tree.map(lambda x: jax.make_array_from_callback(x.shape, sharding, lambda i, x=x: x[i]), tree)
    return jax.tree.map(lambda x: jax.device_put(x, sharding) if not isinstance(x, jax.core.Tracer) else x, tree)


def gathered(out, mesh):
    """A mesh over several hosts: give every process the whole chunk's results."""
    if not spans_processes(mesh):
        return out

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(out, tiled=True))
