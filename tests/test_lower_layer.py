"""Lower layers by protocol and phases by registration: a lower layer written here, in the test, is an environment's lower layer, trains,
is tested and appears in tables, with no change to envs or trainers (nothing there checks for ProMP or VMP).

``Polyline`` is the simplest lower layer there is: its mean is the straight polyline from the demonstrations'
mean start through the via points to their mean goal, its covariance the demonstrations' average spread,
the same at every phase.
"""

import dataclasses

import pytest
import torch
from conftest import TINY_PLANNER
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import check_env_specs

import envs
import hvmp
from trainers.config import CONFIG_DIR
from trainers.evaluate import TEST_MD
from trainers.train import train


class Polyline:
    def __init__(self, knot_z, knot_y, cov):
        self.knot_z, self.knot_y, self._cov = knot_z, knot_y, cov  # [*B, M], [*B, M, D], [D, D]

    @classmethod
    def from_demos(cls, demos, n_basis: int = 20):
        positions = demos.positions if hasattr(demos, "positions") else torch.as_tensor(demos)
        start, goal = positions[:, 0].mean(0), positions[:, -1].mean(0)
        spread = positions - positions.mean(0)
        cov = torch.einsum("nsd,nse->de", spread, spread) / spread.shape[0] / spread.shape[1]
        knot_z = torch.tensor([0.0, 1.0], dtype=positions.dtype, device=positions.device)
        return cls(knot_z, torch.stack([start, goal]), cov + 1e-3 * torch.eye(2, dtype=positions.dtype))

    @property
    def n_dof(self):
        return self.knot_y.shape[-1]

    @property
    def batch_shape(self):
        return self.knot_z.shape[:-1]

    @property
    def dtype(self):
        return self.knot_y.dtype

    @property
    def device(self):
        return self.knot_y.device

    def to(self, device=None, dtype=None):
        return Polyline(
            self.knot_z.to(device, dtype), self.knot_y.to(device, dtype), self._cov.to(device, dtype)
        )

    def condition(self, z_via, y_via):
        z_via, y_via = torch.as_tensor(z_via, dtype=self.dtype), torch.as_tensor(y_via, dtype=self.dtype)
        batch = z_via.shape[:-1]
        z = torch.cat([self.knot_z.expand(*batch, -1), z_via], -1)
        y = torch.cat([self.knot_y.expand(*batch, -1, -1), y_via], -2)
        z, order = z.sort(dim=-1, stable=True)
        return Polyline(z, y.gather(-2, order[..., None].expand_as(y)), self._cov)

    def mean(self, z):
        z = torch.as_tensor(z, dtype=self.dtype, device=self.device)
        knot_z = self.knot_z.expand(*z.shape[:-1], -1) if z.dim() > self.knot_z.dim() else self.knot_z
        z_b = z.expand(*knot_z.shape[:-1], z.shape[-1])
        right = torch.searchsorted(knot_z.contiguous(), z_b.contiguous(), right=True)
        right = right.clamp(1, knot_z.shape[-1] - 1)
        z0, z1 = knot_z.gather(-1, right - 1), knot_z.gather(-1, right)
        knot_y = self.knot_y.expand(*knot_z.shape, self.n_dof)
        index = right[..., None].expand(*right.shape, self.n_dof)
        y0, y1 = knot_y.gather(-2, index - 1), knot_y.gather(-2, index)
        w = ((z_b - z0) / (z1 - z0).clamp_min(1e-9)).clamp(0, 1)[..., None]
        return y0 + w * (y1 - y0)

    def cov(self, z):
        z = torch.as_tensor(z, dtype=self.dtype, device=self.device)
        return self._cov.expand(*self.mean(z).shape[:-1], 2, 2)


def tiny_training(**changes):
    """A training config of a few seconds: 32 env steps, tiny networks, evaluation and test on 4 scenes."""
    overrides = {
        "collector.total_frames": 32,
        "env.num_envs": 4,
        "collector.init_random_frames": 8,
        "optim.batch_size": 8,
        "network.hidden_sizes": "[16]",
        "logger.interval": 16,
        "checkpoint.interval": 16,
        "eval.interval": 16,
        "eval.episodes": 4,
        "eval.max_episode_steps": 10,
        "eval.test_episodes": 4,
        "logger.progress_bar": "false",
        "plan_cache_dir": "null",
        **TINY_PLANNER,
        **changes,
    }
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("train", overrides=[f"{key}={value}" for key, value in overrides.items()])


@pytest.fixture
def polyline():
    envs.register_lower_layer("polyline", Polyline, label="Polyline")
    yield
    envs.LOWER_LAYERS.pop("polyline")


def test_a_custom_lower_layer_satisfies_the_protocol_and_drives_the_env(polyline):
    demos = hvmp.data.load_dataset("angle").standardize()
    assert isinstance(Polyline.from_demos(demos), hvmp.LowerLayer)
    env = envs.make_env("angle", mp="polyline", phase="relu", num_envs=8, seed=0)
    check_env_specs(env)
    rollout = env.rollout(5, break_when_any_done=False)
    assert rollout["next", "reward"].shape == (8, 5, 1)
    # the particle follows the polyline: after one zero-action step from the start it stands on the nominal
    # polyline between start and goal (the via point is its mean at the via phase)
    single = envs.make_env("angle", mp="polyline", phase="linear", num_envs=1, seed=0, start_radius=0.0)
    td = single.reset()
    td = single.step(td.set("action", torch.tensor([[0.0, 0.0, -1.0, 0.0]])))
    z = td["next", "observation"][0, 3]
    nominal = single.mp.mean(z.to(single.mp.dtype)[None])[0]
    torch.testing.assert_close(td["next", "observation"][0, :2], nominal.float(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("mp", ["polyline", "prodmp"])
def test_any_lower_layer_renders_after_a_step(polyline, mp):
    """env.render() draws the conditioned lower layer of the step: a custom one (no indexing, no
    mahalanobis) and ProDMP alike, not only ProMP and VMP."""
    import matplotlib

    matplotlib.use("Agg")
    env = envs.make_env("angle", mp=mp, phase="relu", num_envs=2, seed=0)
    td = env.reset()
    env.render()
    env.step(td.set("action", torch.zeros(2, 4)))
    ax = env.render()
    assert ax.lines  # the particle, the demonstrations and the conditioned mean at least
    matplotlib.pyplot.close("all")


def test_a_custom_lower_layer_trains_tests_and_labels_its_tables(polyline, tmp_path):
    cfg = tiny_training(**{"mp.name": "polyline"})
    episodes = train(cfg, tmp_path / "run")
    assert episodes["episode_return"].numel() == 4
    assert "Polyline ReLU" in (tmp_path / "run" / TEST_MD).read_text()


def test_an_object_without_the_protocol_is_refused_naming_what_it_lacks():
    demos = hvmp.data.load_dataset("angle").standardize()
    with pytest.raises(TypeError, match=r"mp must be a lower layer .* without \[.*'condition'"):
        envs.ViaPointEnv(object(), "relu", demos)
    with pytest.raises(TypeError, match=r"is not a lower layer: it lacks"):
        envs.register_lower_layer("nothing", object)
    with pytest.raises(ValueError, match="lower-case"):
        envs.register_lower_layer("Polyline", Polyline)


# -- a phase registered by a user -----------------------------------------------------------------------------
class SquarePhase(hvmp.phase.Phase):
    """z = 1 - (1 - x)^2 for x < 1: fast at the start, slowing to zero speed at the goal."""

    name = "square"
    alpha_standard = 1.0

    def _psi(self, x):
        return 1.0 - (1.0 - x.clamp(0.0, 1.0)).square()

    def _psi_inv(self, z):
        return 1.0 - (1.0 - z.clamp(0.0, 1.0 - 1e-4)).sqrt()

    def _dpsi(self, x, z):
        return 2.0 * (1.0 - x).clamp_min(0.0)


@pytest.fixture
def square_phase():
    hvmp.phase.register_phase("square", SquarePhase, label="square")
    yield
    hvmp.phase.PHASES.pop("square")
    hvmp.phase.PHASE_LABELS.pop("square")


def test_a_registered_phase_trains_tests_and_fills_sweep_tables_and_plots(square_phase, tmp_path):
    """The failure the registries prevent: a new phase that passed validation and trained, then crashed in the
    test protocol's label tables before the final checkpoint."""
    from trainers.evaluate import aggregate_sweep
    from trainers.plot import plot_learning_curves

    cfg = tiny_training(**{"phase.name": "square"})
    assert train(cfg, tmp_path / "sweep" / "run") is not None
    assert "VMP square" in (tmp_path / "sweep" / "run" / TEST_MD).read_text()
    assert "VMP square" in aggregate_sweep(tmp_path / "sweep", planner=False)
    axes = plot_learning_curves(tmp_path / "sweep")
    assert any("VMP square" in line.get_label() for line in axes[0, 0].lines)


def test_register_phase_refuses_what_is_not_a_phase():
    with pytest.raises(TypeError, match=r"subclass of hvmp\.phase\.Phase"):
        hvmp.phase.register_phase("nothing", object)
    with pytest.raises(ValueError, match="lower-case"):
        hvmp.phase.register_phase("Square", SquarePhase)


def _mirrored_lshape(**kwargs):
    demos = hvmp.data.make_lshape(n_demos=8, n_steps=100, seed=0, **kwargs)
    return dataclasses.replace(demos, positions=demos.positions * torch.tensor([-1.0, 1.0]), name="mirrored")


@pytest.fixture
def mirrored_dataset():
    hvmp.data.register_dataset("mirrored", _mirrored_lshape, label="mirrored l")
    yield
    hvmp.data.unregister_dataset("mirrored")


def test_a_registered_dataset_trains_and_fills_sweep_tables(mirrored_dataset, tmp_path):
    from trainers.evaluate import aggregate_sweep

    assert hvmp.data.load_dataset("mirrored").positions[0, 0, 0] <= 0
    cfg = tiny_training(**{"dataset": "lasa", "dataset.name": "mirrored"})
    assert train(cfg, tmp_path / "sweep" / "run") is not None
    assert "### mirrored" in aggregate_sweep(tmp_path / "sweep", planner=False)


def test_register_dataset_refuses_bad_input():
    with pytest.raises(TypeError, match="loader must be callable"):
        hvmp.data.register_dataset("x", 3)
    with pytest.raises(ValueError, match="without '/'"):
        hvmp.data.register_dataset("lasa/x", _mirrored_lshape)


def test_a_registered_activation_builds_the_networks(tmp_path):
    from torch import nn

    from trainers import factory

    factory.register_activation("silu", nn.SiLU)
    try:
        cfg = tiny_training(**{"network.activation": "silu", "eval.test_at_end": "false"})
        train(cfg, tmp_path / "run")
        env = factory.make_env(cfg, num_envs=2, seed=0)
        actor = factory.make_actor(cfg, env, torch.device("cpu"))
        assert any(isinstance(m, nn.SiLU) for m in actor.modules())
    finally:
        factory.ACTIVATIONS.pop("silu")
    with pytest.raises(TypeError, match=r"torch\.nn\.Module subclass"):
        factory.register_activation("bad", max)
