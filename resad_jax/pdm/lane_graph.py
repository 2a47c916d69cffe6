"""NAVSIM's lane-graph Dijkstra, once, for every map representation (pure Python, no jax).

`pdm.build` runs it on the scenario JSON's lane dicts (PDM-Closed's centerline), `data.route` on
`NuPlanMap` lane objects (OpenScene's driving command, which calls the same NAVSIM search).
"""

from __future__ import annotations

from typing import Callable, Collection, Hashable


def lane_dijkstra(start: Hashable, is_target: Callable[[Hashable], bool],
                  successors: Callable[[Hashable], list], cost: Callable[[Hashable], float],
                  allowed: Collection) -> tuple[list, bool]:
    """NAVSIM `pdm_planner/utils/graph_search/dijkstra.Dijkstra.search`, on lane ids.

    Cheapest chain of lanes (cost of a lane = `cost(id)`, its baseline length) from `start` to the
    first lane popped with `is_target(id)`; only successors in `allowed` are entered. Ties go to the
    earlier queue entry, the start costs 1 (as NAVSIM). If no target is reachable, the chain ends
    at the cheapest of the deepest lanes expanded.

    Returns:
      (the chain of lane ids from `start`, whether a target was reached).
    """
    frontier, dist, dep = [start], [1.0], [1]
    parent = {start: None}
    expanded, expanded_dist, expanded_depth = [], [], []
    expanded_set = set()
    end, found = start, False
    while frontier:
        d, idx = min((v, i) for i, v in enumerate(dist))
        cur, cur_depth = frontier[idx], dep[idx]
        del dist[idx], frontier[idx], dep[idx]
        if is_target(cur):
            end, found = cur, True
            break
        expanded.append(cur)
        expanded_set.add(cur)
        expanded_dist.append(d)
        expanded_depth.append(cur_depth)
        for nxt in successors(cur):
            if nxt not in allowed:
                continue
            alt = d + cost(nxt)
            if nxt not in expanded_set and nxt not in frontier:
                parent[nxt] = cur
                frontier.append(nxt)
                dist.append(alt)
                dep.append(cur_depth + 1)
                end = nxt
            elif nxt in frontier:
                j = frontier.index(nxt)
                if alt < dist[j]:
                    parent[nxt] = cur
                    dist[j] = alt
                    dep[j] = cur_depth + 1
    if not found:
        max_depth = max(expanded_depth)
        idxs = [i for i, v in enumerate(expanded_depth) if v == max_depth]
        _, k = min((expanded_dist[i], j) for j, i in enumerate(idxs))
        end = expanded[idxs[k]]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1], found
