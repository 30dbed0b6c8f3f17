"""Geometry shared by the grid tasks (Dungeon Escape, Baton Pass, Push Block).

Cells are integer ``(x, y)`` with ``y`` growing upwards, inside ``[0, size)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# The five grid actions as (dx, dy): no-op, up, down, left, right. A numpy constant:
# importing the package must not start a JAX backend (jax.distributed needs that).
MOVES = np.array([[0, 0], [0, 1], [0, -1], [-1, 0], [1, 0]], np.int32)


def wall_distances(pos: jax.Array, size: int) -> jax.Array:
    """``pos [..., 2]`` -> ``[..., 4]``: ``(x, size-1-x, y, size-1-y) / (size-1)``,
    the distances to the left, right, bottom and top walls."""
    far = (size - 1) - pos
    return jnp.stack([pos[..., 0], far[..., 0], pos[..., 1], far[..., 1]], axis=-1) / (size - 1)


def uniform_index(u: jax.Array, n: jax.Array | int) -> jax.Array:
    """``floor(n u)`` as int32, for ``u`` uniform on ``[0, 1)``: an index uniform over
    ``0 .. n - 1`` up to the ``2^-23`` grid of a float32 ``u`` (``n`` broadcasts).

    The grid tasks draw their random cells this way, several from one uniform call:
    under a vmap with the RBG keys the trainer uses, every random call (and each of
    the two that ``randint`` makes, and a key split) is an RngBitGenerator call of
    its own, which made resets and spawns the costliest part of a rollout step."""
    n = jnp.asarray(n, jnp.int32)
    return jnp.minimum(jnp.floor(u * n).astype(jnp.int32), n - 1)
