"""The plane's neighbour search (issue 26): a compiled cell list, the kd-tree's pairs exactly.

:func:`~safecbf.control.plane_step.cell_pairs` returns the same set as
:meth:`scipy.spatial.cKDTree.query_pairs` (every pair at distance <= r, each once, i < j) on
random teams in R^1, R^2 and R^3, on points exactly at distance r, duplicates, a team in one
cell, a team spread far wider than its radius, and N = 0, 1, 2; sorted by i, then j; through
the grid (dense or hashed) and pair by pair (the small teams' way) alike. Its cost (O(N) for
a team whose density is bounded) is read off ``python -m safecbf.bench --plane``, not timed
here: a timed test flakes on a shared machine. The run keeps the cell list's pairs within a
skin as candidates while the agents move less than half of it (``_kept_pairs``): at every
step those are the cell list's pairs exactly, in its order.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from safecbf.control.plane_step import (
    SKIN,
    _kept_pairs,
    adjacency_lists,
    cell_pairs,
    cell_workspace,
    close_pairs,
)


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



class Kept:
    """The run's pair list across steps: _kept_pairs with the buffers the run keeps."""

    def __init__(self, n, m, room=None):
        self.ws = cell_workspace(n, m)
        room = 8 * n + 16 if room is None else room
        self.candidates = np.empty((room, 2), dtype=np.int64)
        self.x_ref = np.empty((n, m))
        self.built = np.full(1, -1, dtype=np.int64)
        self.builds = 0

    def __call__(self, x, r, grow=True):
        before = self.x_ref.copy()
        while True:
            out = np.empty((self.candidates.shape[0], 2), dtype=np.int64)
            count = _kept_pairs(x, r, *self.ws, self.candidates, self.x_ref, self.built, out)
            if count >= 0 or not grow:
                break
            assert self.built[0] == -1  # as the run does: larger buffers, the step again
            self.candidates = np.empty((2 * (-count - 1), 2), dtype=np.int64)
        if count >= 0 and self.built[0] >= 0 and not np.array_equal(before, self.x_ref):
            self.builds += 1
        return count, out[:max(count, 0)]


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("n", [12, 300])  # pair by pair, and through the grid
def test_the_kept_pairs_are_the_cell_lists_at_every_step(m, n):
    rng = np.random.default_rng(m * n)
    r = 0.6
    x = rng.uniform(-4, 4, size=(n, m)) * (n / 300) ** (1 / m)
    kept = Kept(n, m)
    steps = 120
    for step in range(steps):
        count, got = kept(x, r)
        assert np.array_equal(got, cell_pairs(x, r)), step
        # most steps a small move (the candidates kept), some a jump (they are found again)
        scale = 0.5 if step % 17 == 16 else 0.01
        x = x + rng.normal(0.0, scale * r, size=x.shape)
    assert 5 <= kept.builds <= steps // 2, kept.builds


def test_two_agents_closing_in_by_more_than_half_the_skin_are_found():
    # two agents a hair beyond (1 + s) r apart when the candidates are found: not one of
    # them. Each moves less than s r / 2 towards the other: still more than r apart, and the
    # candidates are kept. Each moves more (less than s r): within r, and they must be found
    # (the candidates found again), which a list kept until s r would miss.
    r, s = 1.0, SKIN
    far = np.array([[0.0, 0.0], [(1 + s) * r + 1e-6, 0.0], [50.0, 0.0]])
    for each, within in ((0.49 * s * r, False), (0.8 * s * r, True)):
        kept = Kept(3, 2)
        assert kept(far, r)[0] == 0 and kept.builds == 1
        x = far.copy()
        x[0, 0] += each
        x[1, 0] -= each
        count, got = kept(x, r)
        assert count == int(within) and kept.builds == (2 if within else 1)
        assert np.array_equal(got, cell_pairs(x, r))


def test_the_kept_pairs_at_exactly_the_radius_and_non_finite_positions():
    r = 0.25  # a lattice of spacing r: pairs exactly r apart count, a hair below r none
    grid = np.stack(np.meshgrid(*[np.arange(6) * r] * 2, indexing="ij"), -1).reshape(-1, 2)
    kept = Kept(grid.shape[0], 2)
    assert np.array_equal(kept(grid, r)[1], cell_pairs(grid, r))
    assert Kept(grid.shape[0], 2)(grid, np.nextafter(r, 0))[0] == 0  # its own candidates
    x = grid.copy()
    x[3] = np.nan  # a position that is not finite: found again (the cell list decides)
    assert np.array_equal(kept(x, r)[1], cell_pairs(x, r))
    assert Kept(grid.shape[0], 2)(grid, 0.0)[0] == 0


def test_candidates_that_do_not_fit_are_counted_and_nothing_is_kept():
    x = np.zeros((6, 2))  # 15 pairs, room for 4 or 14
    for room in (4, 14):
        kept = Kept(6, 2, room=room)
        count, _ = kept(x, 1.0, grow=False)
        assert count == -(15 + 1) and kept.built[0] == -1
    kept.candidates = np.empty((15, 2), dtype=np.int64)  # the run's larger buffers
    count, got = kept(x, 1.0, grow=False)
    assert count == 15 and np.array_equal(got, cell_pairs(x, 1.0))
    # buffers marked new (-1) are filled again, even where the agents have not moved since
    kept.built[0] = -1
    kept.candidates[:] = 0
    count, got = kept(x, 1.0, grow=False)
    assert count == 15 and np.array_equal(got, cell_pairs(x, 1.0))


@pytest.mark.parametrize("shuffled", [False, True])
def test_each_agents_neighbours_ascending_from_the_pairs(shuffled):
    # the neighbour lists the step reads, against a plain Python transcription: pairs as the
    # cell list gives them (sorted by i, then j) or in any order
    rng = np.random.default_rng(7)
    n = 200
    x = rng.uniform(0, 6, size=(n, 2))
    pairs = cell_pairs(x, 0.7)
    if shuffled:
        pairs = pairs[rng.permutation(len(pairs))]
    indptr, indices = adjacency_lists(pairs, n)
    want = [sorted([j for i, j in pairs.tolist() if i == a] + [i for i, j in pairs.tolist()
                   if j == a]) for a in range(n)]
    assert indptr[0] == 0 and indptr[-1] == 2 * len(pairs)
    assert [indices[indptr[a]:indptr[a + 1]].tolist() for a in range(n)] == want
    assert adjacency_lists(np.zeros((0, 2), dtype=np.int64), 3)[0].tolist() == [0, 0, 0, 0]
