"""The registry of reward terms: a term defined here enters the env's specs, outputs, reward, simulate and
gymnasium info, and through them the trainers' episode fields, logged curves, test and sweep tables and plots.

Every registration is undone by the fixture's teardown, so the other test files see the built-in terms only.
"""

import math
import os
import subprocess
import sys

import matplotlib
import pytest
import torch
from omegaconf import OmegaConf
from test_lower_layer import tiny_training as lower_layer_tiny_training
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.utils import check_env_specs

import envs
from envs import TERM_KEYS, ViaPointConfig, ViaPointGymEnv
from trainers import evaluate
from trainers.config import RUN_CONFIG, validate_config
from trainers.episodes import REWARD_TERMS, EpisodeTracker, episode_fields, reward_terms
from trainers.train import train

#: the default weight the test term is registered with
WEIGHT = 0.5


def height(step: envs.MacroStep) -> torch.Tensor:
    """-y^2 of the particle after the step: a penalty for leaving the x axis, [M]."""
    return -step.position[:, 1].square()


def path_length(step: envs.MacroStep) -> torch.Tensor:
    """Minus the length of the executed part of the segment, from the position before the step, [M]."""
    points = torch.cat([step.s["position"][:, None], step.segment], 1)  # [M, K + 1, 2]
    return -((points[:, 1:] - points[:, :-1]).norm(dim=-1) * step.visited).sum(-1)


@pytest.fixture
def register():
    """``register(name, fn, **kwargs)``: :func:`envs.register_reward_term`, undone after the test."""
    names = []

    def register(name, fn, **kwargs):
        envs.register_reward_term(name, fn, **kwargs)
        names.append(name)

    yield register
    for name in names:
        envs.unregister_reward_term(name)


def make(num_envs=8, **overrides):
    return envs.make_env(
        "lshape", mp="promp", phase="relu", num_envs=num_envs, seed=0, n_basis=10, **overrides
    )


def rollout(env, steps=5):
    """``steps`` steps of the same seeded actions from the same seeded scenes, on any env of one batch size."""
    env.set_seed(0)
    actions = 2.0 * torch.rand(steps, env.batch_size[0], 4, generator=torch.Generator().manual_seed(1)) - 1.0
    calls = iter(range(steps))
    return env.rollout(steps, lambda td: td.set("action", actions[next(calls)]), break_when_any_done=False)


def builtin_reward(env, nxt):
    cfg = env.config
    return (
        cfg.k_sim * nxt["r_sim"]
        + cfg.k_col * nxt["r_col"]
        + cfg.k_goal * nxt["r_goal"]
        + cfg.k_speed * nxt["r_speed"]
    )


# -- the environment ----------------------------------------------------------------------------------------
def test_a_registered_term_enters_specs_outputs_and_reward(register):
    before = make()
    register("r_height", height, weight=WEIGHT, high=0.0, label="height penalty")
    env = make()
    assert env.term_keys == (*TERM_KEYS, "r_height")
    assert env.reward_weights["r_height"] == WEIGHT
    spec = env.reward_spec["r_height"]
    assert spec.shape == (8, 1) and (spec.space.high == 0).all() and (spec.space.low == -math.inf).all()
    check_env_specs(env)

    nxt = rollout(env)["next"]
    # the term is -y^2 of the particle after each step (float32 outputs of float64 dynamics)
    y = nxt["observation"][..., envs.OBSERVATION_LAYOUT.index("robot_y")]
    torch.testing.assert_close(nxt["r_height"][..., 0], -y.square(), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        nxt["reward"], builtin_reward(env, nxt) + WEIGHT * nxt["r_height"], atol=1e-6, rtol=0
    )
    # the built-in terms are what an env built before the registration computes on the same steps
    old = rollout(before)["next"]
    for key in ("reward", *TERM_KEYS):
        expected = old[key] + (WEIGHT * nxt["r_height"] if key == "reward" else 0.0)
        torch.testing.assert_close(nxt[key], expected, atol=1e-6, rtol=0)


def test_an_env_built_before_the_registration_keeps_its_terms(register):
    before = make()
    register("r_height", height, weight=WEIGHT)
    assert before.term_keys == TERM_KEYS
    assert "r_height" not in before.reward_spec.keys()
    check_env_specs(before)
    assert "r_height" not in rollout(before)["next"].keys()
    envs.unregister_reward_term("r_height")
    assert make().term_keys == TERM_KEYS


def test_reward_sum_sums_a_registered_term(register):
    register("r_length", path_length, high=0.0)
    env = TransformedEnv(make(), RewardSum(in_keys=["reward", "r_length"]))
    nxt = rollout(env)["next"]
    # within an env's first episode the running sum is the cumulative sum of the term
    running = nxt["r_length"].cumsum(1)
    first = nxt["done"][..., 0].cumsum(1) - nxt["done"][..., 0].long() == 0  # within each env's first episode
    torch.testing.assert_close(nxt["episode_r_length"][first], running[first], atol=1e-5, rtol=0)
    assert (nxt["r_length"] <= 0).all() and (nxt["r_length"] < 0).any()


def test_reward_weights_override_the_registered_weight(register):
    register("r_height", height, weight=WEIGHT)
    default, doubled, off = (
        make(),
        make(reward_weights={"r_height": 2.0}),
        make(reward_weights={"r_height": 0}),
    )
    assert doubled.reward_weights["r_height"] == 2.0 and off.reward_weights["r_height"] == 0.0
    nxt = {
        name: rollout(env)["next"] for name, env in (("default", default), ("doubled", doubled), ("off", off))
    }
    base = builtin_reward(default, nxt["default"])
    torch.testing.assert_close(
        nxt["doubled"]["reward"], base + 2.0 * nxt["default"]["r_height"], atol=1e-6, rtol=0
    )
    torch.testing.assert_close(nxt["off"]["reward"], base, atol=1e-6, rtol=0)
    assert nxt["off"]["r_height"].ne(0).any()  # still reported, only not weighted
    # the config stays hashable and compares by content
    config = ViaPointConfig(reward_weights={"r_height": 2.0})
    assert hash(config) == hash(ViaPointConfig(reward_weights=(("r_height", 2),)))
    assert dict(config.reward_weights) == {"r_height": 2.0}


def test_simulate_and_the_gym_view_carry_the_term(register):
    register("r_length", path_length, weight=WEIGHT, high=0.0)
    env = make(num_envs=4)
    td = env.reset()
    action = torch.tensor([[0.3, -0.2, 0.5, 0.1]]).expand(4, 4)
    simulated = env.simulate(env.get_state(), action[:, None].double())  # the env's own episodes untouched
    nxt = env.step(td.set("action", action.clone()))["next"]
    for key in ("reward", "r_length"):
        simulated_key = "return" if key == "reward" else key
        torch.testing.assert_close(simulated[simulated_key].float(), nxt[key][:, 0], atol=1e-5, rtol=0)

    gym_env = ViaPointGymEnv(dataset="lshape", mp="promp", phase="relu", n_basis=10, seed=0)
    gym_env.reset(seed=0)
    _, reward, *_, info = gym_env.step(action[0].numpy())
    assert set(info) >= {*TERM_KEYS, "r_length"}
    expected = sum(gym_env.env.reward_weights[key] * info[key] for key in gym_env.env.term_keys)
    assert reward == pytest.approx(expected, abs=1e-5)


def test_bad_registrations_are_refused_naming_the_argument(register):
    with pytest.raises(ValueError, match="name 'r_sim' is a built-in reward term"):
        envs.register_reward_term("r_sim", height)
    for name in ("reward", "position", "success", "episode_reward"):
        with pytest.raises(ValueError, match=f"name '{name}' is a key the environment writes itself"):
            envs.register_reward_term(name, height)
    for name in ("", "r.height", "1st", 3):
        with pytest.raises(ValueError, match="name must be a Python identifier"):
            envs.register_reward_term(name, height)
    with pytest.raises(ValueError, match="fn must be callable"):
        envs.register_reward_term("r_height", 1.0)
    for weight in (math.nan, math.inf):
        with pytest.raises(ValueError, match="weight must be"):
            envs.register_reward_term("r_height", height, weight=weight)
    with pytest.raises(ValueError, match="weight must be a real number"):
        envs.register_reward_term("r_height", height, weight="0.5")
    with pytest.raises(ValueError, match="low must not exceed high"):
        envs.register_reward_term("r_height", height, low=1.0, high=0.0)
    with pytest.raises(ValueError, match="label 'r_goal' already names the reward term 'r_goal'"):
        envs.register_reward_term("r_height", height, label="r_goal")
    with pytest.raises(ValueError, match="'r_col' is a built-in reward term and cannot be unregistered"):
        envs.unregister_reward_term("r_col")
    assert tuple(envs.REWARD_TERMS) == TERM_KEYS  # nothing was registered by the refused calls

    # a term's output is checked when the env calls it
    register("r_wrong", lambda step: step.position)  # [M, 2], not [M]
    with pytest.raises(ValueError, match=r"reward term 'r_wrong' must return shape \[8\], got \[8, 2\]"):
        rollout(make(), steps=1)
    register("r_wrong", lambda step: 0.0)  # registering again replaces the term
    with pytest.raises(
        TypeError, match="reward term 'r_wrong' must return a floating-point tensor, got float"
    ):
        rollout(make(), steps=1)


def test_bad_reward_weights_are_refused_naming_the_field(register):
    register("r_height", height)
    with pytest.raises(
        ValueError, match=r"reward_weights: unknown reward term 'r_nope'; registered terms: \['r_height'\]"
    ):
        ViaPointConfig(reward_weights={"r_nope": 1.0})
    with pytest.raises(ValueError, match="reward_weights: 'r_sim' is a built-in term, weighted by k_sim"):
        ViaPointConfig.from_overrides(reward_weights={"r_sim": 1.0})
    for weight in (math.nan, -math.inf, "1", True):
        with pytest.raises(
            ValueError, match="reward_weights: the weight of 'r_height' must be a finite number"
        ):
            make(reward_weights={"r_height": weight})
    with pytest.raises(ValueError, match="reward_weights must map reward term names to weights"):
        ViaPointConfig(reward_weights=1.0)
    # an env made from a config whose term has gone since
    config = ViaPointConfig(reward_weights={"r_height": 1.0})
    env = make(num_envs=1)
    envs.unregister_reward_term("r_height")
    with pytest.raises(
        ValueError, match=r"reward_weights: reward term\(s\) \['r_height'\] are no longer registered"
    ):
        envs.ViaPointEnv(env.mp, "relu", env.demos, config=config)


def test_the_reserved_keys_are_every_key_the_env_writes_and_the_built_ins_are_the_trainers_terms():
    env = make(num_envs=2)
    written = {*env._s, *env.observation_spec.keys(), *env.full_done_spec.keys(), *env.reward_spec.keys()}
    assert written - set(TERM_KEYS) <= envs.rewards.RESERVED_KEYS
    builtins = [name for name, term in envs.REWARD_TERMS.items() if term.builtin]
    assert builtins == list(TERM_KEYS) and set(REWARD_TERMS) == set(TERM_KEYS)
    assert {envs.REWARD_TERMS[name].weight_field for name in TERM_KEYS} == {
        "k_sim",
        "k_col",
        "k_goal",
        "k_speed",
    }


# -- the trainers -------------------------------------------------------------------------------------------
def test_episode_fields_and_table_rows_put_registered_terms_after_the_built_ins(register):
    register("r_height", height, label="height penalty")
    assert reward_terms() == (*REWARD_TERMS, "r_height")
    fields = episode_fields()
    assert fields[: len(REWARD_TERMS) + 2] == ("episode_return", *REWARD_TERMS, "r_height")
    assert EpisodeTracker(2).fields == fields
    assert EpisodeTracker(2, terms=TERM_KEYS).fields == episode_fields(REWARD_TERMS)
    rows = list(evaluate.table_rows())
    assert rows == ["r", *REWARD_TERMS, "height penalty", "success rate", "number of via points"]
    assert list(evaluate.TEST_ROWS) == ["r", *REWARD_TERMS, "success rate", "number of via points"]


def test_terms_that_clash_with_episode_fields_curves_or_rows_are_refused_before_training(register):
    cfg = tiny_training()
    for name, message in (
        ("episode_length", r"reward term\(s\) \['episode_length'\] clash with episode fields"),
        ("entropy", r"reward term\(s\) \['entropy'\] clash with train/ curves"),
    ):
        register(name, height)
        with pytest.raises(ValueError, match=message):
            validate_config(cfg)
        envs.unregister_reward_term(name)
    register("r_height", height, label="success rate")
    with pytest.raises(ValueError, match="its label 'success rate' is already a row of the test tables"):
        validate_config(cfg)


def tiny_training(**changes):
    """tests/test_lower_layer.py's few-second training config, on the l-shape with 10 basis functions."""
    return lower_layer_tiny_training(**{"dataset": "lshape", "mp.n_basis": 10, **changes})


def read_csv(path):
    return [(int(s), float(v)) for s, v in (line.split(",") for line in path.read_text().splitlines())]


def test_a_registered_term_is_trained_logged_tested_tabled_and_plotted(register, tmp_path):
    from trainers.plot import plot_learning_curves, read_scalars

    register("r_height", height, weight=WEIGHT, high=0.0, label="height penalty")
    run = tmp_path / "sweep" / "run"
    cfg = tiny_training(
        **{"+env.overrides.reward_weights": "{r_height:0.25}", "plan_cache_dir": tmp_path / "plans"}
    )
    episodes = train(cfg, run)
    assert episodes["r_height"].shape == (4,) and (episodes["r_height"] <= 0).all()
    assert OmegaConf.load(run / RUN_CONFIG).env.overrides.reward_weights == {"r_height": 0.25}

    # its curves, under its name, next to the built-in terms'
    scalars = run / "logs" / "scalars"
    for prefix in ("train", "eval", "test"):
        rows = read_csv(scalars / prefix / "r_height.csv")
        assert rows and all(value <= 0 for _, value in rows), prefix
    assert read_csv(scalars / "test" / "r_height.csv")[-1][1] == pytest.approx(
        episodes["r_height"].double().mean().item(), abs=1e-6
    )

    # the run's test table and the sweep's: a row under its label, after the built-in terms
    def labels(path):
        return [line.split(",")[0] for line in path.read_text().splitlines()[1:]]

    table = labels(run / evaluate.TEST_CSV)
    assert table[: table.index("success rate")] == ["r", *REWARD_TERMS, "height penalty"]
    evaluate.evaluate_run(run)  # again, in process: the planner comes from the cache
    assert labels(run / evaluate.TEST_CSV) == table
    summary = evaluate.aggregate_sweep(tmp_path / "sweep")
    assert "| height penalty |" in summary
    assert (
        summary.index("| r_col |") < summary.index("| height penalty |") < summary.index("| success rate |")
    )

    # and its curves, labelled by its label
    assert "r_height" in read_scalars(run, "eval")
    matplotlib.use("Agg")
    axes = plot_learning_curves(run, prefix="eval", metrics=["episode_return", "r_height"])
    assert axes[1, 0].get_ylabel() == "height penalty (summed over the episode)"
    assert axes[1, 0].lines  # the run's curve


PLUGIN = """
import torch
import envs

def _height(step):
    return -step.position[:, 1].square()

envs.register_reward_term("r_plugin", _height, weight=0.25, high=0.0, label="plugin height")
"""


def test_the_command_line_imports_plugins_that_register_terms(tmp_path):
    """``imports=[module]``: a term registered by a user's module trains through the real CLI, in a process of
    its own, and the run's saved config imports it again for the evaluation table; a module that cannot be
    imported is refused before training, naming the key."""
    from test_train import ROOT, cli, overrides

    (tmp_path / "hvmp_plugin_terms.py").write_text(PLUGIN)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    run_dir = tmp_path / "run"
    args = [*overrides(), "imports=[hvmp_plugin_terms]", "+env.overrides.reward_weights={r_plugin:0.5}"]
    result = cli(*args, f"hydra.run.dir={run_dir}", env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (run_dir / "logs/scalars/test/r_plugin.csv").is_file()
    table = subprocess.run(
        [sys.executable, "-m", "trainers.evaluate", f"run={run_dir}", "planner=false"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert table.returncode == 0, table.stderr[-3000:]
    assert "| plugin height |" in table.stdout
    bad = cli(*overrides(), "imports=[no_such_module_here]", f"hydra.run.dir={tmp_path / 'bad'}", env=env)
    assert bad.returncode != 0 and "imports: cannot import 'no_such_module_here'" in bad.stderr
    assert not (tmp_path / "bad" / "checkpoint.pt").exists()


def test_a_non_finite_term_is_refused_naming_it_in_steps_and_simulations(register):
    """A registered term returning NaN would enter the reward unnoticed: a step and a simulation both refuse
    it, naming the term; check_actions=false (the documented switch for input checks) lets it through."""
    register("r_nan", lambda step: torch.where(step.t >= 0, float("nan"), step.t))
    env = make(4)
    td = env.reset()
    state = env.get_state()
    with pytest.raises(ValueError, match=r"reward term\(s\) \['r_nan'\] returned NaN or inf"):
        env.step(td.set("action", torch.zeros(4, 4)))
    with pytest.raises(ValueError, match=r"\['r_nan'\] returned NaN or inf"):
        env.simulate(state, torch.zeros(4, 3, 4))
    unchecked = make(4, check_actions=False)
    out = unchecked.simulate(unchecked.get_state(), torch.zeros(4, 3, 4))
    assert not bool(torch.isfinite(out["return"]).all())


def test_a_refused_step_leaves_the_environment_where_it_was(register):
    register("r_nan", lambda step: torch.where(step.t >= 0, float("nan"), step.t))
    env = make(4)
    td = env.reset()
    before = env.get_state()
    with pytest.raises(ValueError, match="returned NaN or inf"):
        env.step(td.set("action", torch.zeros(4, 4)))
    after = env.get_state()
    assert all(torch.equal(before[key], after[key]) for key in before.keys())
