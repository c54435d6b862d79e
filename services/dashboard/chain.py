"""Where the chain panel puts things: actions on a circle in the order of the likeliest
path, "start" at the centre, each edge's probability beside it, and a tangled chain thinned
to each row's likeliest edge (the panel's title says which; docs/dashboard.md)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["START_NODE", "untangled", "likeliest_path", "circle", "between"]

START_NODE = "start"  # pi's node


def untangled(edges: list[tuple[int | None, int, float]], k: int
              ) -> list[tuple[int | None, int, float]]:
    """A tangled chain (more edges than K + 1, one per row and pi's, would be: rows nearly
    alike, each with several near its best) keeps only each row's likeliest edge, which
    the panel's title says; a clear chain keeps all its rule drew."""
    if len(edges) <= k + 1:
        return edges
    best: dict[int | None, tuple[int | None, int, float]] = {}
    for edge in edges:
        if edge[0] not in best or edge[2] > best[edge[0]][2]:
            best[edge[0]] = edge
    return [e for e in edges if best[e[0]] is e]


def likeliest_path(actions: list[str], start: np.ndarray, matrix: np.ndarray,
                   end_rows: Sequence[int] = ()) -> list[str]:
    """The actions in the order of the chain's likeliest path: from pi's likeliest, each
    next the likeliest not yet taken (the end action's row leads nowhere), then the rest in
    the task's order."""
    k = len(actions)
    path = [int(np.argmax(start))]
    while len(path) < k and path[-1] not in end_rows:
        row = matrix[path[-1]].copy()
        row[path] = -1.0
        path.append(int(np.argmax(row)))
    path += [i for i in range(k) if i not in path]
    return [actions[i] for i in path]


def circle(actions: list[str], radius: float = 200.0) -> dict[str, tuple[float, float]]:
    """Actions on a circle (the first at the top, clockwise), "start" at the centre."""
    k = len(actions)
    nodes = {START_NODE: (0.0, 0.0)}
    for n, a in enumerate(actions):
        angle = 2 * math.pi * n / k - math.pi / 2
        nodes[a] = (radius * math.cos(angle), radius * math.sin(angle))
    return nodes


def between(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    """Where an edge's probability sits: a third of the way from a to b, off to the side
    (so a -> b and b -> a do not share a point); outside the circle for a self-loop."""
    if a == b:
        return (a[0] * 1.25, a[1] * 1.25)
    dx, dy = b[0] - a[0], b[1] - a[1]
    length = math.hypot(dx, dy)
    side = 12.0 / length
    return (a[0] + dx * 0.45 - dy * side, a[1] + dy * 0.45 + dx * side)
