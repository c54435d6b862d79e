"""Orders of conditions for the participants of a study: every permutation, or a balanced
Latin square (Williams' design).

A balanced Latin square of n conditions has n rows (2n when n is odd: the square and its
mirror image): every row is an order of all conditions, every condition stands at every
position equally often, and every condition follows every other one directly equally often
(once; twice when n is odd), so neither a condition's place nor its predecessor favours it.
Participant i takes row i modulo the number of rows.

    balanced_latin_square(4) == [[0, 1, 3, 2], [1, 2, 0, 3], [2, 3, 1, 0], [3, 0, 2, 1]]
"""

from __future__ import annotations

import itertools

__all__ = ["METHODS", "balanced_latin_square", "all_permutations", "orders"]

METHODS = ("latin_square", "permutations")


def balanced_latin_square(n: int) -> list[list[int]]:
    """Williams' design for conditions 0..n-1: n rows (n even) or 2n (n odd, n > 1)."""
    if n < 1:
        raise ValueError(f"a Latin square needs at least one condition, got {n}")
    # The first row zig-zags 0, 1, n-1, 2, n-2, ...; row r adds r to each entry (mod n).
    first, low, high = [0], 1, n - 1
    for i in range(1, n):
        if i % 2:
            first.append(low)
            low += 1
        else:
            first.append(high)
            high -= 1
    rows = [[(c + r) % n for c in first] for r in range(n)]
    if n % 2 and n > 1:  # one condition: one order
        rows += [row[::-1] for row in rows]
    return rows


def all_permutations(n: int) -> list[list[int]]:
    """Every order of conditions 0..n-1 (n! of them), in lexicographic order."""
    if n < 1:
        raise ValueError(f"permutations need at least one condition, got {n}")
    return [list(p) for p in itertools.permutations(range(n))]


def orders(method: str, n: int) -> list[list[int]]:
    """The rows of `method` ("latin_square" or "permutations") for n conditions."""
    if method == "latin_square":
        return balanced_latin_square(n)
    if method == "permutations":
        return all_permutations(n)
    raise ValueError(f"unknown counterbalancing {method!r}; expected one of: {', '.join(METHODS)}")
