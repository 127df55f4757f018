"""Compiled helpers that several ETC steps share: a stable counting sort and union-find.

Private to `plen_locate.etc` (and the refocus locator's components).
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def counting_sort(keys, n_keys):
    """Stable counting sort of ``keys`` (K,) int64 in [0, n_keys); negative keys are left out.

    Returns ``order``, the indices of the kept items by key (in input order within a key), and
    ``first`` (n_keys + 1,): key k's items are ``order[first[k]:first[k + 1]]``.
    """
    first = np.zeros(n_keys + 1, np.int64)
    for i in range(keys.size):
        if keys[i] >= 0:
            first[keys[i] + 1] += 1
    for k in range(n_keys):
        first[k + 1] += first[k]
    order = np.empty(first[n_keys], np.int64)
    fill = first[:-1].copy()
    for i in range(keys.size):
        k = keys[i]
        if k >= 0:
            order[fill[k]] = i
            fill[k] += 1
    return order, first


@njit(cache=True, nogil=True)
def longest_run(first):
    """The most items of one key in a `counting_sort` (0 for none)."""
    longest = 0
    for k in range(first.size - 1):
        longest = max(longest, first[k + 1] - first[k])
    return longest


@njit(cache=True, nogil=True)
def union_find_root(parent, i):
    """Root of ``i`` in the union-find forest ``parent`` (halving the path on the way)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def union_min(root, a, b):
    """Join the components of ``a`` and ``b``; the smaller root stays the root."""
    ra = union_find_root(root, a)
    rb = union_find_root(root, b)
    if ra < rb:
        root[rb] = ra
    elif rb < ra:
        root[ra] = rb
