"""Demonstration data: LASA shapes, the hand-made l-shape, the Demonstrations container (issue section 2)."""

import dataclasses

import numpy as np
import pytest
import torch

from hvmp.data import DATASETS, Demonstrations, lasa_names, load_dataset, load_lasa, make_lshape

F64 = torch.float64
THESIS_LASA = ["Angle", "Sine", "BendedLine"]


def relative_spread(demos):
    """Mean across-demo standard deviation per step over the mean path length: a scale-free spread."""
    p = demos.positions.double()
    path = p.diff(dim=1).norm(dim=-1).sum(1).mean()
    return float(p.std(0).norm(dim=-1).mean() / path)


# -- LASA ---------------------------------------------------------------------------------------------
def test_all_30_lasa_shapes_load():
    names = lasa_names()
    assert len(names) == 30 and set(THESIS_LASA) <= set(names)
    for name in names:
        demos = load_lasa(name)
        assert demos.positions.shape == (7, 1000, 2), name
        assert demos.name == f"LASA/{name}"
        # LASA motions all converge to the target at the origin, within the +-50 mm workspace
        assert float(demos.positions[:, -1].abs().max()) < 1e-6, name
        assert float(demos.positions.abs().max()) <= 50.0 + 1e-4, name


def test_lasa_names_are_case_insensitive_and_resample():
    assert torch.equal(load_lasa("angle").positions, load_lasa("Angle").positions)
    short = load_lasa("Sine", n_steps=334)  # 999 / 333 = 3: every third original step
    assert short.positions.shape == (7, 334, 2)
    # linear interpolation at the original samples reproduces them (float32 rounding of the weights)
    torch.testing.assert_close(short.positions, load_lasa("Sine").positions[:, ::3], atol=1e-4, rtol=0)


@pytest.mark.parametrize("key", sorted(DATASETS))
def test_thesis_datasets_by_config_name(key):
    demos = load_dataset(key)
    assert demos.name.endswith(DATASETS[key])
    assert demos.n_dof == 2 and demos.n_demos >= 7


def test_dataset_names_ignore_case_and_separators():
    assert torch.equal(load_dataset("bended_line").positions, load_lasa("BendedLine").positions)
    assert torch.equal(load_dataset("Bended-Line").positions, load_lasa("BendedLine").positions)
    assert load_dataset("lshape", n_demos=3).n_demos == 3  # keywords go to make_lshape


# -- l-shape ------------------------------------------------------------------------------------------
def test_lshape_is_reproducible_by_seed():
    assert torch.equal(make_lshape(seed=3).positions, make_lshape(seed=3).positions)
    assert not torch.equal(make_lshape(seed=3).positions, make_lshape(seed=4).positions)
    assert make_lshape().positions.shape == (20, 200, 2)


def test_lshape_geometry_and_spread():
    spread = 0.08
    demos = make_lshape(n_demos=400, seed=1, spread=spread)
    p = demos.positions.double()
    # start (0, 1), goal (1, 0), each with std `spread`; 400 demos: the means' standard error is
    # spread / 20 = 0.004 and the std's is spread / sqrt(800) = 3.5 %; allow 4 of each. The corner-rounding
    # moving average also pulls each end up to a quarter window (<= 0.05) along its stroke.
    torch.testing.assert_close(
        p[:, 0].mean(0), torch.tensor([0.0, 1.0], dtype=F64), atol=0.016 + 0.05, rtol=0
    )
    torch.testing.assert_close(
        p[:, -1].mean(0), torch.tensor([1.0, 0.0], dtype=F64), atol=0.016 + 0.05, rtol=0
    )
    for ends in (p[:, 0], p[:, -1]):
        assert bool(((ends.std(0) - spread).abs() <= 4 * 0.035 * spread).all())
    # down the vertical stroke, round a corner near the origin (smoothed by up to 0.1), out to the right
    corner_dist = p.norm(dim=-1).min(1).values
    assert float(corner_dist.median()) < 0.15


def test_lshape_speed_is_bell_shaped():
    # minimum-jerk timing: at rest at both ends, fastest mid-motion
    speed = make_lshape(n_demos=5, seed=0).positions.diff(dim=1).norm(dim=-1)  # [N, T-1]
    peak = speed.max(1).values
    assert bool((speed[:, 0] < 1e-3 * peak).all() and (speed[:, -1] < 1e-3 * peak).all())
    middle = speed.argmax(1).double() / speed.shape[1]
    assert bool(((middle > 0.3) & (middle < 0.7)).all())


def test_lshape_has_more_demos_and_a_larger_spread_than_lasa():
    lshape = make_lshape()
    for name in THESIS_LASA:
        lasa = load_lasa(name)
        assert lshape.n_demos > lasa.n_demos
        assert relative_spread(lshape) > relative_spread(lasa), name


# -- Demonstrations ----------------------------------------------------------------------------------------
def test_standardize_gives_the_canonical_space(float64_default):
    raw = load_lasa("Angle")
    assert raw.positions.dtype == F64
    canon = raw.standardize()
    flat = canon.positions.reshape(-1, 2)
    # float64 mean and unbiased std over 7000 points
    torch.testing.assert_close(flat.mean(0), torch.zeros(2, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(flat.std(0), torch.ones(2, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(canon.to_original(canon.positions), raw.positions, atol=1e-12, rtol=0)
    torch.testing.assert_close(canon.to_canonical(raw.positions), canon.positions, atol=1e-12, rtol=0)
    # standardizing again is (numerically) the identity and still maps back to the original units
    twice = canon.standardize()
    torch.testing.assert_close(twice.positions, canon.positions, atol=1e-12, rtol=0)
    torch.testing.assert_close(twice.to_original(twice.positions), raw.positions, atol=1e-12, rtol=0)


def test_summaries_and_phase_grid(demos):
    torch.testing.assert_close(demos.mean_start, demos.positions[:, 0].mean(0), atol=0, rtol=0)
    torch.testing.assert_close(demos.mean_goal, demos.positions[:, -1].mean(0), atol=0, rtol=0)
    assert torch.equal(demos.phases, torch.linspace(0, 1, demos.n_steps, dtype=F64))
    assert (demos.n_demos, demos.n_steps, demos.n_dof) == (8, 100, 2)
    assert "n_demos=8" in repr(demos)
    with pytest.raises(dataclasses.FrozenInstanceError):
        demos.name = "x"


def test_from_ragged_resamples_to_a_common_grid():
    # straight lines at different sampling rates: linear interpolation reproduces them exactly
    lengths = [50, 80, 123]
    ragged = [np.linspace([0.0, 1.0], [2.0, -1.0], n) + i for i, n in enumerate(lengths)]
    demos = Demonstrations.from_ragged(ragged, name="lines")
    assert demos.positions.shape == (3, 123, 2) and demos.name == "lines"
    grid = torch.linspace(0, 1, 123, dtype=F64)[:, None]
    for i in range(3):
        line = torch.tensor([0.0, 1.0], dtype=F64) + i + grid * torch.tensor([2.0, -2.0], dtype=F64)
        torch.testing.assert_close(demos.positions[i].double(), line, atol=1e-6, rtol=0)  # float32 storage
    assert Demonstrations.from_ragged(ragged, n_steps=30).n_steps == 30


def test_resample_keeps_endpoints(demos):
    short = demos.resample(17)
    assert short.positions.shape == (8, 17, 2) and short.positions.dtype == F64
    torch.testing.assert_close(short.positions[:, [0, -1]], demos.positions[:, [0, -1]], atol=1e-12, rtol=0)
    # the affine map to the original units travels along
    assert torch.equal(short.scale, demos.scale) and torch.equal(short.offset, demos.offset)


def test_to_converts_every_tensor(demos):
    moved = demos.to(dtype=torch.float32)
    assert moved.positions.dtype == moved.offset.dtype == moved.scale.dtype == torch.float32


def test_numpy_positions_are_accepted():
    demos = Demonstrations(np.zeros((2, 5, 3)))
    assert isinstance(demos.positions, torch.Tensor) and demos.n_dof == 3
    assert torch.equal(demos.scale, torch.ones(3)) and torch.equal(demos.offset, torch.zeros(3))


# -- inputs a user passes by hand (a review's findings) ----------------------------------------------------
def test_integer_positions_and_misshapen_offsets_are_refused_at_construction():
    with pytest.raises(TypeError, match=r"positions must be floating-point, got dtype torch\.int64"):
        Demonstrations(torch.zeros(2, 3, 2, dtype=torch.long))
    with pytest.raises(
        ValueError, match=r"offset must be a tensor of shape \(2,\) \(one per DoF\), got \(3,\)"
    ):
        Demonstrations(torch.zeros(2, 3, 2), offset=torch.zeros(3))


@pytest.mark.parametrize("n_steps", [0, 1, 2.5, True])
def test_a_grid_of_fewer_than_two_steps_is_refused_everywhere(n_steps):
    for call in (
        lambda: load_lasa("Angle", n_steps=n_steps),
        lambda: Demonstrations.from_ragged([np.zeros((5, 2)), np.ones((7, 2))], n_steps=n_steps),
        lambda: make_lshape(n_demos=2, n_steps=20).resample(n_steps),
    ):
        with pytest.raises(ValueError, match="n_steps must be an integer >= 2"):
            call()


def test_numpy_integers_are_integers():
    assert make_lshape(n_demos=2, n_steps=20).resample(np.int64(7)).n_steps == 7


def test_unknown_names_list_the_registered_datasets_and_unregistering_keeps_builtin_labels():
    from hvmp.data import register_dataset, unregister_dataset

    register_dataset("mine", lambda **kw: make_lshape(n_demos=2, n_steps=10))
    try:
        with pytest.raises(ValueError, match=r"choose a registered one \(mine, matched exactly\), 'lshape'"):
            load_dataset("Mine")
    finally:
        unregister_dataset("mine")
    register_dataset("angle", lambda **kw: make_lshape(n_demos=2, n_steps=10), label="my angle")
    unregister_dataset("angle")
    assert DATASETS["angle"] == "Angle"
    assert "mine" not in DATASETS


def test_every_lasa_shape_loads_by_its_own_name_and_folded_spellings():
    """Leaf_1, JShape_2, Multi_Models_1-4: LASA's own names have underscores, which the lookup folded on one
    side only (seven of the thirty shapes the error message offered were refused)."""
    for name in lasa_names():
        assert load_dataset(name).positions.shape[-1] == 2
    torch.testing.assert_close(
        load_dataset("multi-models-3").positions, load_dataset("Multi_Models_3").positions
    )
