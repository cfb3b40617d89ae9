"""Ground-truth grid solver: interpolation, value iteration, files, the hj_reachability check."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.benchmarks import spec
from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.groundtruth import dubins_grid
from latentshield.groundtruth import (
    Grid,
    ValueFunction,
    fixed_point,
    hj_brt,
    interpolate,
    interpolation_stencil,
    load,
    solve,
    solved_spec,
    unsafe_iou,
)

ANYSAFE = spec("dubins-anysafe")


@pytest.fixture(scope="module")
def small_solution() -> ValueFunction:
    return solve(ANYSAFE, n=21, gamma=1.0, dtype=torch.float64, tol=1e-9)


def random_states(n: int, lo: float = -1.5, hi: float = 1.5, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=torch.float64)
    theta = -math.pi + 2 * math.pi * torch.rand(n, 1, generator=g, dtype=torch.float64)
    return torch.cat([xy, theta], dim=-1)


def randn(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    return torch.randn(shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------------------- grid
def test_grid_from_box_axes():
    grid = Grid.from_box(*ANYSAFE.bounds, 11, n_theta=8)
    assert grid.shape == (11, 11, 8)
    assert grid.size == 11 * 11 * 8
    assert float(grid.x[0]) == -1.5 and float(grid.x[-1]) == 1.5
    expected_theta = -math.pi + 2 * math.pi * torch.arange(8, dtype=torch.float64) / 8
    assert torch.allclose(grid.theta, expected_theta)
    assert float(grid.theta[-1]) < math.pi
    states = grid.states()
    assert states.shape == (11, 11, 8, 3)
    assert float(states[3, 4, 5, 0]) == float(grid.x[3])
    assert float(states[3, 4, 5, 1]) == float(grid.y[4])
    assert float(states[3, 4, 5, 2]) == float(grid.theta[5])
    assert Grid.from_box(*ANYSAFE.bounds, 5).shape == (5, 5, 5)
    assert dubins_grid(ANYSAFE, 11, n_theta=8) == grid  # the Dubins adapter: spec.bounds


def test_interpolation_exact_on_nodes():
    grid = Grid.from_box(*ANYSAFE.bounds, 9, n_theta=7)
    values = randn(grid.shape, seed=1)
    out = interpolate(values, grid, grid.states())
    assert torch.allclose(out, values, atol=1e-12)


def test_interpolation_exact_on_multilinear_functions():
    grid = Grid.from_box(*ANYSAFE.bounds, 9, n_theta=12)

    def f(s: torch.Tensor) -> torch.Tensor:
        return 1.0 + 2.0 * s[..., 0] - 3.0 * s[..., 1] + 0.5 * s[..., 0] * s[..., 1]

    values = f(grid.states())
    states = random_states(500)
    assert torch.allclose(interpolate(values, grid, states), f(states), atol=1e-12)
    # Linear in θ between nodes 0 and N-1 (away from the seam).
    theta_values = grid.states()[..., 2] * (1.0 + grid.states()[..., 0])
    inner = states.clone()
    inner[:, 2] = inner[:, 2].clamp(float(grid.theta[0]), float(grid.theta[-1]))
    expected = inner[:, 2] * (1.0 + inner[:, 0])
    assert torch.allclose(interpolate(theta_values, grid, inner), expected, atol=1e-12)


def test_interpolation_periodic_in_theta():
    grid = Grid.from_box(*ANYSAFE.bounds, 7, n_theta=10)
    values = randn(grid.shape, seed=2)
    states = random_states(200)
    base = interpolate(values, grid, states)
    for turns in (-2, 1, 3):
        shifted = states.clone()
        shifted[:, 2] += 2 * math.pi * turns
        assert torch.allclose(interpolate(values, grid, shifted), base, atol=1e-9)
    # Across the seam: halfway between the last node and θ = π ≡ -π (node 0).
    half = float(grid.theta[-1]) + math.pi / len(grid.theta)
    s = torch.tensor([[float(grid.x[2]), float(grid.y[3]), half]], dtype=torch.float64)
    expected = 0.5 * (values[2, 3, -1] + values[2, 3, 0])
    assert torch.allclose(interpolate(values, grid, s), expected.reshape(1), atol=1e-12)


def test_interpolation_clamps_outside_the_box():
    grid = Grid.from_box(*ANYSAFE.bounds, 7, n_theta=6)
    values = randn(grid.shape, seed=3)
    states = random_states(100, lo=-4.0, hi=4.0)
    clamped = states.clone()
    clamped[:, :2] = clamped[:, :2].clamp(-1.5, 1.5)
    assert torch.allclose(interpolate(values, grid, states), interpolate(values, grid, clamped))


def test_stencil_weights_form_a_partition_of_unity():
    grid = Grid.from_box(*ANYSAFE.bounds, 8, n_theta=9)
    states = random_states(300, lo=-2.0, hi=2.0).to(torch.float32)
    idx, w = interpolation_stencil(grid, states)
    assert idx.shape == (300, 8) and idx.dtype == torch.int64 and w.dtype == torch.float32
    assert bool((w >= 0).all()) and torch.allclose(w.sum(-1), torch.ones(300))
    assert int(idx.min()) >= 0 and int(idx.max()) < grid.size
    values = torch.randn(grid.shape)
    assert torch.allclose((values.reshape(-1)[idx] * w).sum(-1), interpolate(values, grid, states))


# ---------------------------------------------------------------------------------------- 1-D
def drift_chain(n: int, cells: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """i → min(i + cells, n - 1): the last state absorbs. One action, stencil of one point."""
    idx = torch.clamp(torch.arange(n) + cells, max=n - 1).reshape(1, n, 1)
    return idx, torch.ones(1, n, 1, dtype=torch.float64)


@pytest.mark.parametrize("gamma", [1.0, 0.99, 0.9, 0.5])
def test_1d_drift_towards_failure_closed_form(gamma):
    # ℓ_i = 1 - β i decreasing to -1: continuing is always worse than stopping, so the
    # undiscounted value is ℓ_{N-1} = -1 everywhere and the discounted one is
    # V_i = (1-γ) Σ_{m<M} γ^m ℓ_{i+m} + γ^M ℓ_{N-1}, M = N - 1 - i.
    n = 40
    beta = 2.0 / (n - 1)
    ell = 1.0 - beta * torch.arange(n, dtype=torch.float64)
    idx, w = drift_chain(n)
    v, residual, iterations = fixed_point(ell, idx, w, gamma, tol=1e-13, max_iters=1000)
    i = torch.arange(n, dtype=torch.float64)
    m = n - 1 - i
    if gamma == 1.0:
        expected = torch.full((n,), -1.0, dtype=torch.float64)
    else:
        g = gamma
        c = ell
        sum_m_gm = g * (1 - m * g ** (m - 1) + (m - 1) * g**m) / (1 - g) ** 2
        expected = (c * (1 - g**m) - beta * (1 - g) * sum_m_gm) + g**m * ell[-1]
    assert torch.allclose(v, expected, atol=1e-6, rtol=0)
    assert residual < 1e-13 and iterations <= n + 1


@pytest.mark.parametrize("gamma", [1.0, 0.95])
def test_1d_drift_away_from_failure_stops_at_once(gamma):
    # ℓ increasing along the drift: stopping now is the worst, so V = ℓ for every γ.
    n = 30
    ell = torch.linspace(-1.0, 2.0, n, dtype=torch.float64)
    v, residual, _ = fixed_point(ell, *drift_chain(n), gamma, tol=1e-12)
    assert torch.allclose(v, ell, atol=1e-12)
    assert residual < 1e-12


def test_1d_undiscounted_is_suffix_minimum():
    n = 64
    x = torch.linspace(0.0, 1.0, n, dtype=torch.float64)
    ell = torch.cos(7.0 * x) + 0.3 * x
    v, _, _ = fixed_point(ell, *drift_chain(n), 1.0, tol=1e-12)
    expected = torch.flip(torch.cummin(torch.flip(ell, [0]), 0).values, [0])
    assert torch.allclose(v, expected, atol=1e-12)
    # Two cells at a time: the minimum over every other state.
    v2, _, _ = fixed_point(ell, *drift_chain(n, cells=2), 1.0, tol=1e-12)
    for i in (0, 1, 10, 33, n - 1):
        path = list(range(i, n, 2)) + [n - 1]
        assert math.isclose(float(v2[i]), float(ell[path].min()), abs_tol=1e-12)


def test_1d_max_over_actions_picks_the_best():
    # With "stay" available as well as "drift right", staying keeps ℓ_i forever: V = ℓ.
    n = 25
    ell = torch.linspace(1.0, -1.0, n, dtype=torch.float64)
    idx_right, w_right = drift_chain(n)
    idx_stay = torch.arange(n).reshape(1, n, 1)
    idx = torch.cat([idx_right, idx_stay])
    w = torch.ones(2, n, 1, dtype=torch.float64)
    for gamma in (1.0, 0.9):
        v, _, _ = fixed_point(ell, idx, w, gamma, tol=1e-12)
        assert torch.allclose(v, ell, atol=1e-12)
    del w_right


def test_1d_fractional_drift_converges_geometrically_and_reports_it():
    # Half a cell per step with linear interpolation: mass leaks to the absorbing end at rate
    # 1/2 per step, so V → ℓ_{N-1} only asymptotically; the residual is what is left.
    n = 10
    ell = torch.linspace(1.0, -1.0, n, dtype=torch.float64)
    i = torch.arange(n)
    idx = torch.stack([i, torch.clamp(i + 1, max=n - 1)], dim=-1).reshape(1, n, 2)
    w = torch.full((1, n, 2), 0.5, dtype=torch.float64)
    v, residual, iterations = fixed_point(ell, idx, w, 1.0, tol=1e-10, max_iters=10_000)
    assert residual < 1e-10
    assert torch.allclose(v, torch.full((n,), -1.0, dtype=torch.float64), atol=1e-8)
    v_few, residual_few, it_few = fixed_point(ell, idx, w, 1.0, tol=1e-10, max_iters=5)
    assert it_few == 5 and residual_few >= 1e-10
    assert bool((v_few >= v - 1e-12).all())  # monotone from above
    assert iterations > 5


def test_fixed_point_progress_and_errors():
    n = 12
    ell = torch.linspace(1.0, -1.0, n, dtype=torch.float64)
    idx, w = drift_chain(n)
    calls: list[int] = []
    _, _, iterations = fixed_point(ell, idx, w, 1.0, tol=1e-12, progress=calls.append)
    assert calls == [1] * iterations
    for bad_gamma in (0.0, -0.5, 1.5, math.nan, True):
        with pytest.raises(ValueError, match="gamma"):
            fixed_point(ell, idx, w, bad_gamma)
    with pytest.raises(ValueError, match="tol"):
        fixed_point(ell, idx, w, 1.0, tol=0.0)
    with pytest.raises(ValueError, match="max_iters"):
        fixed_point(ell, idx, w, 1.0, max_iters=0)
    with pytest.raises(ValueError, match=r"\(K, S"):
        fixed_point(ell, idx[:, :-1], w[:, :-1], 1.0)
    with pytest.raises(ValueError, match="dtype"):
        fixed_point(ell, idx, w.float(), 1.0)
    with pytest.raises(ValueError, match="indices must lie"):
        fixed_point(ell, idx + n, w, 1.0)
    with pytest.raises(ValueError, match="sum to 1"):
        fixed_point(ell, idx, 0.5 * w, 1.0)
    with pytest.raises(ValueError, match="finite"):
        fixed_point(torch.full((n,), math.inf, dtype=torch.float64), idx, w, 1.0)


# ---------------------------------------------------------------------------------------- Dubins
def test_dubins_invariants(small_solution):
    vf = small_solution
    ell = dynamics.margin(ANYSAFE, vf.grid.states())
    assert vf.converged and vf.residual < vf.tol
    assert bool((vf.V <= ell + 1e-12).all())
    assert bool((vf.V[ell < 0] < 0).all())
    assert float((vf.V < 0).double().mean()) > float((ell < 0).double().mean())
    discounted = solve(ANYSAFE, n=21, gamma=0.99, dtype=torch.float64, tol=1e-9)
    assert discounted.converged
    assert bool((discounted.V <= ell + 1e-12).all())
    assert bool((discounted.V[ell < 0] < 0).all())
    assert bool((discounted.V >= vf.V - 1e-9).all())  # discounting only raises V (V_1 ≤ V_γ ≤ ℓ)
    m = vf.metrics()
    assert m["iterations"] == vf.iterations and m["nx"] == 21 and m["gamma"] == 1.0
    assert set(m) >= {"solve_seconds", "residual", "iterations", "converged", "gamma"}


def test_dubins_query_matches_grid_and_is_periodic(small_solution):
    vf = small_solution
    states = vf.grid.states()
    assert torch.allclose(vf.query(states), vf.V, atol=1e-12)
    s = random_states(50)
    wrapped = s.clone()
    wrapped[:, 2] += 2 * math.pi
    assert torch.allclose(vf.query(s), vf.query(wrapped), atol=1e-9)
    assert vf.query(s[0]).shape == ()


def test_dubins_budget_exhausted_is_reported():
    vf = solve(ANYSAFE, n=11, gamma=1.0, max_iters=3)
    assert vf.iterations == 3 and not vf.converged and vf.residual >= vf.tol
    assert vf.V.dtype == torch.float32


def test_dubins_gap_solves():
    vf = solve(spec("dubins-gap"), n=15, gamma=0.9)
    assert vf.converged and vf.spec["name"] == "dubins-gap"
    assert solved_spec(vf) == spec("dubins-gap")


def test_save_load_round_trip(tmp_path, small_solution):
    vf = small_solution
    path = vf.save(tmp_path / "gt")
    assert path.name == "value.npz"
    with np.load(path, allow_pickle=False) as data:
        assert data["V"].shape == (len(data["x"]), len(data["y"]), len(data["theta"]))
        assert np.array_equal(data["V"], vf.V.numpy())
    back = load(tmp_path / "gt")
    assert back.grid == vf.grid
    assert torch.equal(back.V, vf.V)
    assert back.metrics() == vf.metrics()
    assert back.spec == vf.spec and back.actions == vf.actions
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "nowhere")


def test_solve_dispatches_through_the_benchmark(monkeypatch):
    # groundtruth.solve is the spec's Benchmark.solve: the same grid, values and record
    direct = benchmarks.get(ANYSAFE).solve(ANYSAFE, n=7, n_theta=6, gamma=0.9,
                                           dtype=torch.float64)
    via = solve(ANYSAFE, n=7, n_theta=6, gamma=0.9, dtype=torch.float64)
    assert via.grid == direct.grid and torch.equal(via.V, direct.V)
    assert (via.iterations, via.residual, via.spec) == (direct.iterations, direct.residual,
                                                        direct.spec)
    assert solved_spec(via) == ANYSAFE
    # and it asks the registry for the benchmark, whatever it is
    calls = []

    class Fake:
        def solve(self, spec, **options):
            calls.append(("solve", spec, options))
            return "value"

        def solve_hj(self, spec, **options):
            calls.append(("solve_hj", spec, options))
            return "tube"

    monkeypatch.setattr(benchmarks, "get", lambda spec: Fake())
    assert solve("a spec", 9, gamma=0.5) == "value"
    assert hj_brt("a spec", 5, 1.0, accuracy="low") == "tube"
    assert calls == [("solve", "a spec", {"gamma": 0.5, "n": 9}),
                     ("solve_hj", "a spec", {"grid": 5, "horizon": 1.0, "accuracy": "low"})]


def test_solve_bad_input():
    with pytest.raises(ValueError, match="gamma"):
        solve(ANYSAFE, n=5, gamma=0.0)
    with pytest.raises(ValueError, match="gamma"):
        solve(ANYSAFE, n=5, gamma=1.01)
    with pytest.raises(ValueError, match="n must"):
        solve(ANYSAFE, n=2)
    with pytest.raises(ValueError, match="n_theta"):
        solve(ANYSAFE, n=5, n_theta=2)
    with pytest.raises(ValueError, match="n_actions"):
        solve(ANYSAFE, n=5, n_actions=1)
    with pytest.raises(ValueError, match="dtype"):
        solve(ANYSAFE, n=5, dtype=torch.int32)
    with pytest.raises(ValueError, match="no failure set"):
        solve(spec("dubins-gap", obstacles=()), n=5)
    with pytest.raises(TypeError):
        solve("dubins-anysafe", n=5)  # type: ignore[arg-type]
    grid = Grid.from_box(*ANYSAFE.bounds, 5)
    with pytest.raises(ValueError, match="shape"):
        interpolate(torch.zeros(4, 5, 5), grid, torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        interpolation_stencil(grid, torch.zeros(2, 2))


# ---------------------------------------------------------------------------------------- hj
def test_unsafe_iou():
    grid = Grid.from_box(*ANYSAFE.bounds, 11, n_theta=4)
    ell = dynamics.margin(ANYSAFE, grid.states())
    assert unsafe_iou(ell, ell, grid) == 1.0
    assert unsafe_iou(ell, -ell, grid) == 0.0
    assert unsafe_iou(torch.ones(grid.shape), torch.ones(grid.shape), grid) == 1.0
    shifted = dynamics.margin(spec("dubins-anysafe", constraint=(0.3, 0.0)), grid.states())
    assert 0.0 < unsafe_iou(ell, shifted, grid) < 1.0


def test_hj_brt_import_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "hj_reachability", None)
    with pytest.raises(ImportError, match=r"latentshield\[gt\]"):
        hj_brt(ANYSAFE, 5, horizon=0.1)


def test_matches_hj_reachability_tube():
    pytest.importorskip("jax")
    pytest.importorskip("hj_reachability")
    vf = solve(ANYSAFE, n=61, gamma=1.0)
    assert vf.converged
    tube = hj_brt(ANYSAFE, vf.grid, horizon=2.0)
    # The tube has converged by then: half a second less gives the same unsafe set.
    shorter = hj_brt(ANYSAFE, vf.grid, horizon=1.5)
    assert unsafe_iou(tube, shorter, vf.grid) > 0.999
    assert unsafe_iou(vf.V, tube, vf.grid, box=1.0) >= 0.97
