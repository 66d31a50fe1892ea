"""Campaign bands (workers/bands.py): the partition covers the frequency axis, each probe point
lies in its band, and the band κ bounds are upper bounds of κ on a dense grid of the band."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ccert.workers.bands import band_partition, band_points, kappa_band_sups
from ccert.workers.lti import StateSpace
from ccert.workers.nugap import graph_basis, kappa_from_bases


@pytest.mark.parametrize("dt", [None, 0.1])
def test_partition_covers_the_axis_and_points_lie_inside(dt: float | None) -> None:
    omega = np.logspace(-3, 3, 200)
    edges = band_partition(omega, 24, dt)
    assert edges[0] == 0.0
    assert edges[-1] == (np.inf if dt is None else np.pi / dt)
    assert np.all(np.diff(edges) > 0)
    assert len(edges) <= 25
    pts = band_points(edges)
    assert len(pts) == len(edges) - 1
    for (lo, hi), w in zip(itertools.pairwise(edges), pts, strict=True):
        assert lo < w < hi


def _lowpass(k: float, a: float) -> StateSpace:
    return StateSpace(np.array([[-a]]), np.array([[1.0]]), np.array([[k * a]]), np.zeros((1, 1)))


def test_band_kappa_bounds_dominate_a_dense_grid() -> None:
    Ci, Cj = _lowpass(2.0, 1.0), _lowpass(3.0, 5.0)
    edges = band_partition(np.logspace(-2, 2, 100), 8, None)
    sups = kappa_band_sups(Ci, Cj, edges)
    assert np.all(sups <= 1.0)
    for (lo, hi), sup in zip(itertools.pairwise(edges), sups, strict=True):
        w = np.logspace(np.log10(max(lo, 1e-4)), np.log10(min(hi, 1e4)), 400)
        k = kappa_from_bases(graph_basis(Ci, w), graph_basis(Cj, w))
        assert float(k.max()) <= sup + 1e-9


def test_band_counts_continuous_and_discrete() -> None:
    # continuous time: the B bands asked for; discrete time: one fewer, ending at π/dt
    omega = np.logspace(-3, 3, 200)
    assert len(band_partition(omega, 24, None)) - 1 == 24
    assert len(band_partition(omega, 24, 0.1)) - 1 == 23
