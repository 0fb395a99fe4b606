"""The plane's neighbour search (issue 26): a compiled cell list, the kd-tree's pairs exactly.

:func:`~safecbf.control.plane_step.cell_pairs` returns the same set as
:meth:`scipy.spatial.cKDTree.query_pairs` (every pair at distance <= r, each once, i < j) on
random teams in R^1, R^2 and R^3, on points exactly at distance r, duplicates, a team in one
cell, a team spread far wider than its radius, and N = 0, 1, 2; sorted by i, then j; through
the grid (dense or hashed) and pair by pair (the small teams' way) alike. Its cost (O(N) for
a team whose density is bounded) is read off ``python -m safecbf.bench --plane``, not timed
here: a timed test flakes on a shared machine.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from safecbf.control.plane_step import cell_pairs, close_pairs


def kd_set(x, r):
    if x.shape[0] < 2:
        return set()
    return set(map(tuple, cKDTree(x).query_pairs(r, output_type="ndarray").tolist()))


def check(x, r):
    got = cell_pairs(x, r)
    assert got.dtype == np.int64 and got.shape[1:] == (2,)
    for brute_below in (0, 10**9):  # through the grid always, pair by pair always
        assert np.array_equal(cell_pairs(x, r, brute_below=brute_below), got)
    pairs = list(map(tuple, got.tolist()))
    assert pairs == sorted(pairs), "not sorted by i, then j"
    assert len(pairs) == len(set(pairs)), "a pair twice"
    assert all(i < j for i, j in pairs)
    assert set(pairs) == kd_set(x, r)
    return pairs


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("seed", range(4))
def test_random_teams_have_the_kd_trees_pairs(m, seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 400))
    x = rng.uniform(-5, 5, size=(n, m)) * rng.uniform(0.1, 3, size=m)
    for r in (0.05, 0.3, 1.0, 4.0, 30.0):
        check(x, r)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_points_exactly_at_the_radius_count_and_a_hair_beyond_do_not(m):
    # a lattice of spacing r: neighbours along an axis are exactly r apart (binary fractions)
    r = 0.25
    grid = np.stack(np.meshgrid(*[np.arange(5) * r] * m, indexing="ij"), -1).reshape(-1, m)
    pairs = check(grid, r)
    assert len(pairs) == m * 4 * 5 ** (m - 1)  # the lattice's edges, no diagonal
    check(grid + 1e3, r)  # far from the origin: the cells' rounding differs
    check(grid - 7.3, r)
    check(grid, np.nextafter(r, 0))  # just below r: none
    assert cell_pairs(grid, np.nextafter(r, 0)).shape == (0, 2)
    # decimal distances whose squares round: the kd-tree's test decides
    x = np.zeros((2, m))
    x[1, 0], x[1, -1] = 0.3, 0.4 if m > 1 else 0.3
    for rr in (0.5, 0.3, np.nextafter(0.5, 1), np.nextafter(0.3, 0)):
        check(x, rr)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_duplicates_one_cell_and_tiny_teams(m):
    rng = np.random.default_rng(m)
    base = rng.uniform(-1, 1, size=(30, m))
    dup = np.concatenate([base, base, base[:5]])  # duplicates: distance 0
    pairs = check(dup, 0.2)
    assert (0, 30) in pairs
    one_cell = rng.uniform(0, 0.01, size=(50, m))
    assert len(check(one_cell, 1.0)) == 50 * 49 // 2
    for n in (0, 1, 2):
        x = rng.uniform(0, 1, size=(n, m))
        check(x, 2.0)
        assert cell_pairs(x, 0.0).shape == (0, 2)
    assert check(np.zeros((2, m)), 1e-300) == [(0, 1)]


def test_a_team_far_wider_than_its_radius_and_the_tree_helper_agree():
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.uniform(-1e12, 1e12, size=(100, 2)),
                        rng.uniform(0, 1e-3, size=(100, 2))])
    check(x, 1e-4)
    check(x, 1e11)
    y = rng.uniform(-3, 3, size=(300, 2))
    assert set(map(tuple, close_pairs(y, 0.7).tolist())) == set(map(tuple, cell_pairs(y, 0.7)
                                                                     .tolist()))

