"""The enhanced DP seam (eq. 10), its cost (eqs. 11-13) and temporal propagation (eq. 14).

A *path* (see stitching/seam.py): one vertical run per column -- it enters column i at
entry[i] (within one row of exit[i-1]: the three moves from column i-1), runs up or down inside
the column (the two within-column moves of eq. 10) to exit[i]; its cost is the sum of e over
every visited pixel. The brute force below enumerates all such paths.
"""

from __future__ import annotations

import numpy as np
import pytest

from stitching.seam import (
    BLOCKED,
    DPSeamFinder,
    EnhancedDP,
    enhanced_dp,
    gradient_cost,
    path_cost,
    temporal_penalty,
)


def brute_force(cost: np.ndarray, runs: bool = True) -> float:
    """Minimum path cost by exhaustive search (branch and bound over all (entry, exit) runs)."""
    rows, cols = cost.shape
    if runs:
        choices = [(a, b) for a in range(rows) for b in range(rows)]
    else:
        choices = [(a, a) for a in range(rows)]  # the plain 3-neighbour DP's paths
    run = {(a, b): cost[min(a, b) : max(a, b) + 1].sum(axis=0) for a, b in choices}
    best = np.inf

    def search(i: int, prev_exit: int | None, total: float) -> None:
        nonlocal best
        if total >= best:
            return
        if i == cols:
            best = total
            return
        for a, b in choices:
            if prev_exit is not None and abs(a - prev_exit) > 1:
                continue
            search(i + 1, b, total + run[a, b][i])

    search(0, None, 0.0)
    return best


def assert_valid_path(path, rows: int, cols: int) -> None:
    assert path.entry.shape == path.exit.shape == (cols,)
    assert ((path.entry >= 0) & (path.entry < rows)).all()
    assert ((path.exit >= 0) & (path.exit < rows)).all()
    assert (np.abs(path.entry[1:] - path.exit[:-1]) <= 1).all()


def staircase_cost(rng: np.random.Generator, rows: int = 4, cols: int = 5) -> np.ndarray:
    """Random costs with a cheap corridor that jumps across the whole grid inside one column
    (a 3-neighbour path can only follow a jump of at most two rows through the run's cells):
    expensive cells 4..8, corridor cells 0..1, so the optimum usually needs a vertical run."""
    cost = 4 + 4 * rng.random((rows, cols))
    k = rng.integers(1, cols - 1)
    r1, r2 = (0, rows - 1) if rng.random() < 0.5 else (rows - 1, 0)
    cost[r1, :k] = rng.random(k)
    lo, hi = min(r1, r2), max(r1, r2)
    cost[lo : hi + 1, k] = rng.random(hi - lo + 1)
    cost[r2, k + 1 :] = rng.random(cols - k - 1)
    return cost


def test_dp_equals_brute_force_on_small_random_costs():
    rng = np.random.default_rng(1)
    needed_runs = 0
    for trial in range(120):
        if trial % 2:
            cost = rng.random((4, 5)) * 10
        else:
            cost = staircase_cost(rng)
        path = enhanced_dp(cost)
        best = brute_force(cost)
        assert_valid_path(path, 4, 5)
        assert path.cost == pytest.approx(best, abs=1e-9)
        assert path_cost(cost, path.entry, path.exit) == pytest.approx(best, abs=1e-9)
        if brute_force(cost, runs=False) > best + 1e-9:
            needed_runs += 1
    # The comparison covered many grids whose optimum needs the within-column moves.
    assert needed_runs >= 30


def test_dp_uses_within_column_moves_for_a_steep_corridor():
    # A cheap corridor that drops three rows between columns 1 and 2: only a vertical run in
    # one column (cost 4 x 0) follows it; the 3-neighbour DP must cross expensive pixels.
    cost = np.full((5, 4), 9.0)
    cost[0, 0:2] = 0
    cost[0:4, 2] = 0
    cost[3, 2:] = 0
    path = enhanced_dp(cost)
    assert path.cost == pytest.approx(0.0)
    assert path.exit[2] - path.entry[2] >= 2  # a vertical run of at least three pixels
    assert brute_force(cost, runs=False) > 8


@pytest.mark.parametrize("shape", [(1, 6), (6, 1), (3, 3), (7, 2)])
def test_dp_edge_shapes(shape):
    rng = np.random.default_rng(sum(shape))
    cost = rng.random(shape)
    path = enhanced_dp(cost)
    assert_valid_path(path, *shape)
    assert path.cost == pytest.approx(brute_force(cost), abs=1e-9)


def test_one_dp_solves_many_costs_of_its_shape():
    rng = np.random.default_rng(3)
    dp = EnhancedDP((4, 5))
    for _ in range(5):
        cost = rng.random((4, 5))
        assert dp.solve(cost).cost == pytest.approx(brute_force(cost), abs=1e-9)
    with pytest.raises(ValueError):
        dp.solve(np.zeros((5, 4)))


def test_gradient_cost_is_normalised_and_blocks_outside_the_overlap():
    rng = np.random.default_rng(4)
    a = rng.random((20, 30)).astype(np.float32) * 255
    b = a + rng.normal(0, 5, a.shape).astype(np.float32)
    allowed = np.ones(a.shape, bool)
    allowed[:3] = False
    e = gradient_cost(a, b, allowed)
    # e = Sm + Sd, each divided by its mean over the overlap: the mean of e there is 2.
    assert float(e[allowed].mean()) == pytest.approx(2.0, rel=1e-3)
    assert (e[~allowed] == BLOCKED).all()
    # Where the images differ in structure, Sd (and so e) is larger.
    b2 = b.copy()
    b2[10:14, 10:14] += 120
    e2 = gradient_cost(a, b2, allowed)
    assert e2[9:15, 9:15].mean() > 2 * e2[allowed].mean()


def test_temporal_penalty_is_the_distance_to_the_previous_seam():
    prev = enhanced_dp(np.array([[0, 9, 9], [9, 0, 9], [9, 9, 0], [9, 9, 9.0]]))
    D = temporal_penalty(prev, 4, 0.5)
    assert D.shape == (4, 3)
    np.testing.assert_allclose(D[:, 0], [0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(D[:, 2], [1.0, 0.5, 0, 0.5])


def test_temporal_term_keeps_the_seam_on_a_static_noisy_cost():
    """A weak static texture under fresh sensor noise every frame (noise-dominated cost):
    without eq. 14 the seam wanders, with it the seam stays where it was."""
    rng = np.random.default_rng(5)
    base = rng.random((24, 60)).astype(np.float32) * 40 + 100
    allowed = np.ones(base.shape, bool)

    def moved(weight: float) -> float:
        finder = DPSeamFinder(allowed, temporal_weight=weight)
        seams = []
        for _ in range(12):
            a = base + rng.normal(0, 2, base.shape).astype(np.float32)
            b = base + rng.normal(0, 2, base.shape).astype(np.float32)
            seams.append(finder.find(a, b).exit)
        # Share of columns whose seam row changed, per frame (after the first two).
        return float(np.mean([np.mean(s != t) for s, t in zip(seams[1:], seams[2:], strict=False)]))

    assert moved(0.0) > 0.5
    assert moved(0.5) < 0.25
    assert moved(1.0) < 0.1
