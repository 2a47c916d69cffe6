"""Exact linear assignment in jnp, jit- and vmap-able: optax's Hungarian algorithm
(`optax.assignment.hungarian_algorithm`; pyproject pins optax >= 0.2.5, which has it) behind the
column-per-row interface the agent loss uses.

Used by the agent loss to match the 30 predicted boxes to the 30 ground-truth boxes inside the
jitted train step (NAVSIM's Transfuser loss calls scipy's `linear_sum_assignment` on the host). The
project's own shortest-augmenting-path solver was replaced by optax's (#15: use a kept library where it
does the job): on the tested sizes (30 x 30, 4 x 9, 1 x 1, 7 x 7; ties and a 1e3 dynamic range) both
reach scipy's optimal total cost on all 160 cases, and optax's takes 20 ms per 64 jitted 30 x 30
problems on the 2-core CPU against 16 ms for the old one (under load; compile excluded). When
several optima exist the permutation may differ from scipy's; the agent loss is the same for any of
them (tied columns are padded ground-truth slots, whose box loss is masked and whose class target is 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def linear_sum_assignment(cost: jax.Array) -> jax.Array:
    """Minimum-cost assignment of every row to a distinct column.

    Args:
      cost: float [n, m] with n <= m (finite values).

    Returns:
      int32 [n]: `col_for_row`, the column assigned to each row; `cost[arange(n), col_for_row].sum()`
      is the minimum over all injective assignments.

    Batch with `jax.vmap`. Raises ValueError (at trace time) when n > m; transpose first.
    """
    cost = jnp.asarray(cost)
    if cost.ndim != 2:
        raise ValueError(f"linear_sum_assignment: cost must be [n, m], got shape {cost.shape}")
    n, m = cost.shape
    if n > m:
        raise ValueError(f"linear_sum_assignment: needs rows <= columns, got {n} x {m}; pass cost.T")
    if n == 0:
        return jnp.zeros((0,), jnp.int32)
    if not jnp.issubdtype(cost.dtype, jnp.floating):
        cost = cost.astype(jnp.float32)
    rows, cols = optax.assignment.hungarian_algorithm(cost)  # min(n, m) = n pairs
    return jnp.zeros((n,), jnp.int32).at[rows].set(cols.astype(jnp.int32))
