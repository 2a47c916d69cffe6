"""Exact linear assignment (Hungarian / Kuhn-Munkres with potentials) in jnp, jit- and vmap-able.

Used by the agent loss to match the 30 predicted boxes to the 30 ground-truth boxes inside the
jitted train step (NAVSIM's Transfuser loss calls scipy's `linear_sum_assignment` on the host).

The algorithm is the O(n^2 m) shortest-augmenting-path Hungarian method with row/column potentials
(the formulation in e-maxx / Jonker-Volgenant without the initialisation heuristics). The inner scan
over columns is vectorised, so one jitted call runs n * (at most m) small vector steps; for 30 x 30
that is a few hundred microseconds on a CPU. The result is an optimal assignment (same total cost as
scipy; when several optima exist the permutation may differ).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def linear_sum_assignment(cost: jax.Array) -> jax.Array:
    """Minimum-cost assignment of every row to a distinct column.

    Args:
      cost: float [n, m] with n <= m (finite values). Computed in the input dtype (float32
        recommended; float64 when x64 is enabled).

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
    dtype = cost.dtype if jnp.issubdtype(cost.dtype, jnp.floating) else jnp.float32
    # 1-based padding: row 0 / column 0 are the virtual source of the augmenting-path search.
    a = jnp.zeros((n + 1, m + 1), dtype).at[1:, 1:].set(cost.astype(dtype))
    inf = jnp.asarray(jnp.finfo(dtype).max, dtype)
    cols = jnp.arange(m + 1)

    def add_row(i, carry):
        u, v, p, way = carry
        p = p.at[0].set(i)
        minv = jnp.full((m + 1,), inf, dtype)
        used = jnp.zeros((m + 1,), bool)

        def search_cond(s):
            _, _, p_, _, _, _, j0 = s
            return p_[j0] != 0

        def search_body(s):
            u_, v_, p_, way_, minv_, used_, j0 = s
            used_ = used_.at[j0].set(True)
            i0 = p_[j0]
            cur = a[i0] - u_[i0] - v_
            better = (~used_) & (cur < minv_)
            minv_ = jnp.where(better, cur, minv_)
            way_ = jnp.where(better, j0, way_)
            masked = jnp.where(used_, inf, minv_)
            j1 = jnp.argmin(masked)
            delta = masked[j1]
            # Used columns: shift the potentials of their rows and themselves; others: reduce minv.
            u_ = u_.at[p_].add(jnp.where(used_, delta, 0).astype(dtype))
            v_ = jnp.where(used_, v_ - delta, v_)
            minv_ = jnp.where(used_, minv_, minv_ - delta)
            return u_, v_, p_, way_, minv_, used_, j1

        # The first iteration always runs (p[0] = i != 0).
        u, v, p, way, minv, used, j0 = jax.lax.while_loop(
            search_cond, search_body, (u, v, p, way, minv, used, jnp.asarray(0, jnp.int32))
        )

        def aug_cond(s):
            _, j0_ = s
            return j0_ != 0

        def aug_body(s):
            p_, j0_ = s
            j1 = way[j0_]
            p_ = p_.at[j0_].set(p_[j1])
            return p_, j1

        p, _ = jax.lax.while_loop(aug_cond, aug_body, (p, j0))
        return u, v, p, way

    init = (
        jnp.zeros((n + 1,), dtype),
        jnp.zeros((m + 1,), dtype),
        jnp.zeros((m + 1,), jnp.int32),
        jnp.zeros((m + 1,), jnp.int32),
    )
    _, _, p, _ = jax.lax.fori_loop(1, n + 1, add_row, init)
    # p[j] = row assigned to column j (1-based, 0 = free). Invert to a column per row.
    rows = p[1:]
    col_for_row = jnp.zeros((n + 1,), jnp.int32).at[rows].set(cols[1:].astype(jnp.int32) - 1)
    del cols
    return col_for_row[1:]
