"""Splitting a batch axis across devices with ``jax.sharding`` and ``shard_map``.

Every batched workload of the toolkit (one test cloud against a library of
demonstration clouds, hyper-parameter sweeps, batches of simulated episodes)
is a function applied independently to each row of a leading batch axis.
:func:`sharded_vmap` runs such a function on a 1-D device :class:`Mesh`: the
batch is padded to a multiple of the device count (by repeating its last row;
the padding is sliced off again), placed with
``NamedSharding(mesh, PartitionSpec("batch"))`` so that each device holds its
own contiguous shard, and mapped with ``jax.shard_map`` so that each device
runs ``vmap(fn)`` on its shard with no communication.  Arguments marked
``None`` in ``in_axes`` are replicated.

One host: ``batch_mesh()`` takes every local device (several GPUs, or CPU
devices made with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``).
Several hosts: call ``jax.distributed.initialize()`` on every process first;
``batch_mesh(jax.devices())`` then spans all hosts' devices and each process
must pass the same global batch (see the README's cluster section).
"""

from __future__ import annotations

import functools
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def batch_mesh(devices: Optional[Sequence] = None, axis_name: str = AXIS) -> Mesh:
    """A 1-D device mesh for splitting a batch axis.

    Args:
      devices: the devices to use (default: every local device,
        ``jax.local_devices()``); an int ``k`` takes the first ``k`` local devices.
      axis_name: name of the mesh axis.

    Returns:
      ``jax.sharding.Mesh`` of shape ``(len(devices),)``.
    """
    if devices is None:
        devices = jax.local_devices()
    elif isinstance(devices, (int, np.integer)):
        local = jax.local_devices()
        if not 1 <= int(devices) <= len(local):
            raise ValueError(f"devices must be in [1, {len(local)}] (local devices), got {devices}")
        devices = local[: int(devices)]
    devices = list(devices)
    if not devices:
        raise ValueError("devices is empty")
    return Mesh(np.asarray(devices, dtype=object), (axis_name,))


def _pad_rows(a, b_padded):
    b = a.shape[0]
    if b == b_padded:
        return a
    tail = jnp.broadcast_to(a[-1:], (b_padded - b,) + a.shape[1:])
    return jnp.concatenate([jnp.asarray(a), tail.astype(a.dtype)], axis=0)


def shard_batch(tree, mesh: Mesh, axis_name: str = AXIS):
    """Places every leaf's leading axis across ``mesh`` (its length must divide evenly)."""
    sharding = NamedSharding(mesh, PartitionSpec(axis_name))
    n_dev = mesh.shape[axis_name]
    for leaf in jax.tree.leaves(tree):
        if jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] % n_dev:
            raise ValueError(f"leading axis {jnp.shape(leaf)[:1]} does not split over {n_dev} devices")
    return jax.device_put(tree, sharding)


class ShardedMap:
    """``vmap(fn)`` split over a mesh (see :func:`sharded_vmap`); a callable.

    ``place(*args)`` pads and places the batched arguments and returns
    ``(placed_args, b)``; ``jitted(n_args)`` is the ``jit`` of the
    ``shard_map`` for that many arguments; ``lower(*args)`` returns
    ``(lowered, placed_args, b)`` so that compile and run can be timed apart
    (``lowered.compile()(*placed_args)``); ``unpad(out, b)`` drops the padding.
    """

    def __init__(self, fn: Callable, mesh: Mesh, in_axes, axis_name: str, batched: bool = False):
        self.fn, self.mesh, self.in_axes, self.axis_name = fn, mesh, in_axes, axis_name
        self.batched = batched
        self.n_devices = mesh.shape[axis_name]
        functools.update_wrapper(self, fn)

    def _axes(self, n_args):
        axes = self.in_axes
        axes = (axes,) * n_args if not isinstance(axes, (tuple, list)) else tuple(axes)
        if len(axes) != n_args:
            raise ValueError(f"in_axes has {len(axes)} entries for {n_args} arguments")
        if any(a not in (0, None) for a in axes):
            raise ValueError(f"in_axes entries must be 0 or None, got {axes}")
        return axes

    def place(self, *args):
        axes = self._axes(len(args))
        sizes = {int(jnp.shape(leaf)[0]) for a, ax in zip(args, axes) if ax == 0
                 for leaf in jax.tree.leaves(a)}
        if not sizes:
            raise ValueError("at least one argument must be batched (in_axes 0)")
        if len(sizes) != 1:
            raise ValueError(f"batched arguments disagree on the batch size: {sorted(sizes)}")
        b = sizes.pop()
        b_padded = -(-b // self.n_devices) * self.n_devices
        padded = tuple(jax.tree.map(lambda leaf: _pad_rows(jnp.asarray(leaf), b_padded), a)
                       if ax == 0 else a for a, ax in zip(args, axes))
        placed = tuple(shard_batch(a, self.mesh, self.axis_name) if ax == 0 else
                       jax.device_put(a, NamedSharding(self.mesh, PartitionSpec()))
                       for a, ax in zip(padded, axes))
        return placed, b

    def jitted(self, n_args: int):
        return _compiled(self.fn, self.mesh, self.axis_name, self._axes(n_args), self.batched)

    def unpad(self, out, b: int):
        leaves = jax.tree.leaves(out)
        if not leaves or jnp.shape(leaves[0])[0] == b:
            return out
        return jax.tree.map(lambda leaf: leaf[:b], out)

    def __call__(self, *args):
        placed, b = self.place(*args)
        return self.unpad(self.jitted(len(args))(*placed), b)

    def lower(self, *args):
        """``(lowered, placed_args, b)`` for the batched arguments."""
        placed, b = self.place(*args)
        return self.jitted(len(args)).lower(*placed), placed, b


def sharded_vmap(fn: Callable, mesh: Optional[Mesh] = None, *, in_axes=0,
                 axis_name: str = AXIS, batched: bool = False) -> ShardedMap:
    """``vmap(fn)`` with its batch split across the devices of ``mesh``.

    Args:
      fn: function of one batch row's arguments (pytrees of arrays); it must
        not depend on other rows (the usual case: registrations, episodes).
      mesh: a 1-D mesh from :func:`batch_mesh` (default: all local devices).
      in_axes: ``0`` (every positional argument batched along axis 0) or a
        tuple with ``0`` or ``None`` (replicated) per positional argument.
      axis_name: the mesh axis to split over.
      batched: ``fn`` already maps over the leading axis of its batched
        arguments (any length) and is applied to each device's shard as is,
        instead of ``vmap(fn)``.

    Returns:
      A :class:`ShardedMap`: called with the batched arguments it returns
      ``vmap(fn)``'s outputs (leading axis ``B``), global arrays sharded over
      the mesh along their first axis when ``B`` divides evenly (padding rows
      are sliced off otherwise).  Each device runs ``vmap(fn)`` on its own
      rows, so the result equals ``jax.vmap(fn)`` (bit-identical in the tests
      on CPU devices).
    """
    mesh = batch_mesh(axis_name=axis_name) if mesh is None else mesh
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh must be a jax.sharding.Mesh (see batch_mesh), got "
                        f"{type(mesh).__name__}")
    if axis_name not in mesh.shape:
        raise ValueError(f"mesh has no axis {axis_name!r}: axes {tuple(mesh.shape)}")
    return ShardedMap(fn, mesh, in_axes, axis_name, batched)


@functools.lru_cache(maxsize=64)
def _compiled(fn, mesh, axis_name, axes, batched=False):
    spec = PartitionSpec(axis_name)
    in_specs = tuple(spec if ax == 0 else PartitionSpec() for ax in axes)
    local = fn if batched else jax.vmap(fn, in_axes=axes)
    mapped = jax.shard_map(local, mesh=mesh, in_specs=in_specs,
                           out_specs=spec, check_vma=False)
    return jax.jit(mapped)
