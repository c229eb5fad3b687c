"""The reference planner (trainers.plan) and the environment API it stands on (get_state, set_state, simulate,
the path-similarity outputs), the unfinished episodes of run_episodes, the planner's cache and its CLI, and
the planner's transitions as prior data (trainers.planner_data).

Everything runs on the angle / VMP / ReLU cell (the default cell of configs/train.yaml) with small planner
settings; the whole file takes well under a minute on two cores. Returns are compared in float32 with
``atol=1e-4`` (the same float32 dynamics evaluated in differently sized batches differ by ~1e-7).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY_PLANNER
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import envs
import trainers.plan
import trainers.planner_data as planner_data
from envs.viapoint import SCENE_KEYS, TERM_KEYS
from trainers.config import CONFIG_DIR
from trainers.episodes import EPISODE_FIELDS, run_episodes
from trainers.factory import (
    LOSS_KEYS,
    batch_split,
    make_env,
    make_loss,
    make_optimizer,
    make_sac_agent,
    make_update,
)
from trainers.plan import PlannerConfig, plan, plan_episodes, planner_test

ROOT = Path(__file__).resolve().parent.parent
#: tolerance on returns (float32)
ATOL = 1e-4
#: a moderate planner: solves every scene of the cell below, a fraction of a second for 16 scenes
MODERATE = {"candidates": 32, "iterations": 4, "replan_iterations": 2, "elites": 6, "kept_elites": 2}
#: the action with the shortest segment (dt_min): too short to finish the motion in a few macro steps, and
#: (in the scenes used here) to reach the obstacle
SLOW = torch.tensor([0.0, 0.0, -1.0, 0.0])


def cell(n: int, **overrides) -> envs.ViaPointEnv:
    """The angle / VMP / ReLU environment as the trainer builds it (20 basis functions, float32)."""
    return envs.make_env("angle", mp="vmp", phase="relu", num_envs=n, seed=0, n_basis=20, **overrides)


def scenes(env, seed: int) -> TensorDict:
    """The start states of the scenes drawn from ``seed``."""
    env.set_seed(seed)
    env.reset()
    return env.get_state()


def replay(env, state: TensorDict, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    """Play ``actions [N, H, 4]`` from ``state`` with ``env.step``, each row until its episode ends.

    Rows that ended keep being stepped (the batch steps together) but nothing after their end is counted.
    """
    n = actions.shape[0]
    env.set_state(state)
    sums = {key: torch.zeros(n) for key in ("return", *TERM_KEYS)}
    steps = torch.zeros(n, dtype=torch.long)
    done, success, collision = (torch.zeros(n, dtype=torch.bool) for _ in range(3))
    for h in range(actions.shape[1]):
        td = TensorDict({"observation": env.observation(), "action": actions[:, h].float()}, [n])
        nxt = env.step(td)["next"]
        running = ~done
        for key in sums:
            value = nxt["reward" if key == "return" else key].reshape(-1)
            sums[key] += torch.where(running, value, torch.zeros_like(value))
        steps += running.long()
        success |= running & nxt["success"].reshape(-1)
        collision |= running & nxt["collision"].reshape(-1)
        done |= nxt["done"].reshape(-1)
        if bool(done.all()):
            break
    return {**sums, "steps": steps, "success": success, "collision": collision, "done": done}


def constant(action: torch.Tensor):
    """A policy (TensorDict in, TensorDict with ``"action"`` out) that plays ``action [4]`` or ``[N, 4]``."""

    def policy(td):
        return td.set("action", action.expand(td.batch_size[0], 4).clone())

    return policy


def assert_same_state(a: TensorDict, b: TensorDict):
    assert set(a.keys()) == set(b.keys()) == set(SCENE_KEYS)
    for key in SCENE_KEYS:
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def env16():
    return cell(16)


@pytest.fixture(scope="module")
def planned(env16):
    """The planner through the first episode of 16 scenes, open loop and receding horizon, and the zero action."""
    out = {}
    for receding in (False, True):
        config = PlannerConfig(**MODERATE, receding=receding)
        out[receding] = plan_episodes(env16, config, seed=0, max_steps=10)
    out["zero"] = run_episodes(env16, constant(torch.zeros(4)), seed=0, max_steps=10)
    return out


# -- plan() ------------------------------------------------------------------------------------------------
def test_a_plan_replayed_in_the_env_earns_the_return_plan_reported():
    env = cell(4)
    state = scenes(env, 3)
    config = PlannerConfig(**MODERATE)
    actions, returns = plan(env, state, config)
    assert actions.shape == (4, config.horizon, 4) and returns.shape == (4,)
    assert actions.abs().max() <= 1.0
    played = replay(env, state, actions)
    simulated = env.simulate(state, actions)
    torch.testing.assert_close(played["return"], returns, atol=ATOL, rtol=0)
    torch.testing.assert_close(simulated["return"], returns, atol=ATOL, rtol=0)
    assert torch.equal(simulated["steps"], played["steps"])
    assert torch.equal(simulated["success"], played["success"])
    assert played["done"].all()  # episodes of this cell take 1-4 macro steps, well within the horizon


def test_planning_scenes_together_or_one_at_a_time_gives_the_same_plans():
    env = cell(4)
    state = scenes(env, 5)
    config = PlannerConfig(**MODERATE, seed=3)
    actions, returns = plan(env, state, config)
    alone = [plan(env, state[i : i + 1], config) for i in range(4)]
    torch.testing.assert_close(torch.cat([r for _, r in alone]), returns, atol=ATOL, rtol=0)
    torch.testing.assert_close(torch.cat([a for a, _ in alone]), actions, atol=ATOL, rtol=0)
    # the noise seed matters: another one finds other sequences
    other, _ = plan(env, state, PlannerConfig(**MODERATE, seed=4))
    assert not torch.allclose(other, actions)


def test_the_planner_beats_the_nominal_motion_and_solves_most_scenes(env16, planned):
    # per scene: the first population holds the zero sequence itself, so no plan is worse than it
    state = scenes(env16, 0)
    config = PlannerConfig(**MODERATE)
    _, returns = plan(env16, state, config)
    zero = env16.simulate(state, torch.zeros(16, config.horizon, 4))["return"]
    assert (returns >= zero - ATOL).all()
    # as episodes: the nominal motion hits the obstacle in (nearly) every scene, the planner in none (measured:
    # success 1.0 in both modes, mean r about 0.1 and 0.3 against -8.3 for the zero action)
    zero_r = planned["zero"]["episode_return"].mean()
    assert planned["zero"]["success"].mean() <= 0.25
    for receding in (False, True):
        episodes = planned[receding]
        assert set(EPISODE_FIELDS) <= set(episodes)
        assert episodes["env"].tolist() == list(range(16))  # one record per scene, in scene order
        assert episodes["success"].mean() >= 0.75, receding
        assert episodes["unfinished"].sum() == 0
        assert episodes["episode_return"].mean() > zero_r + 5.0, receding
        assert float(episodes["ms_per_scene"]) > 0.0


def test_receding_horizon_is_never_worse_than_open_loop(planned):
    # The first plan is the same; every re-plan starts from the rest of the last plan (candidate 0 of its
    # first population), so per scene it can only improve on it. Measured: +0.24 on average over these 16
    # scenes (+0.24 to +0.38 over four scene seeds), never below 0.
    open_loop, receding = planned[False]["episode_return"], planned[True]["episode_return"]
    assert (receding >= open_loop - ATOL).all()
    assert receding.mean() >= open_loop.mean() + 0.05


# -- the environment's planning API ------------------------------------------------------------------------
def test_simulate_matches_stepping_stops_rows_at_their_end_and_leaves_the_env_alone():
    env = cell(6)
    state = scenes(env, 11)
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(6, 3, 4, generator=g) * 2 - 1
    actions[3:] = SLOW  # these three are still running after 3 macro steps
    # the env's own episodes elsewhere: one step further
    env.step(TensorDict({"action": torch.rand(6, 4, generator=g) * 2 - 1}, [6]))
    own, own_observation = env.get_state(), env.observation()
    own_snapshots = [env.snapshot(i) for i in range(6)]

    simulated = env.simulate(state, actions)
    assert simulated.batch_size == (6,)
    assert_same_state(env.get_state(), own)
    assert torch.equal(env.observation(), own_observation)
    for i, snapshot in enumerate(own_snapshots):
        after = env.snapshot(i)
        assert all(torch.equal(torch.as_tensor(after[k]), torch.as_tensor(v)) for k, v in snapshot.items())

    played = replay(env, state, actions)
    for key in ("return", *TERM_KEYS):
        torch.testing.assert_close(simulated[key], played[key], atol=ATOL, rtol=0, msg=key)
    for key in ("steps", "success", "collision", "done"):
        assert torch.equal(simulated[key], played[key]), key
    assert simulated["steps"].tolist()[3:] == [3, 3, 3] and not simulated["done"][3:].any()
    assert (
        simulated["steps"][:3] < 3
    ).any()  # some rows ended early (here: collisions) and were not stepped on
    assert (simulated["done"] == (simulated["success"] | simulated["collision"])).all()


def test_get_state_and_set_state_round_trip():
    env = cell(4)
    td = env.reset()
    saved = env.get_state()
    reference = saved.clone()
    assert saved.batch_size == (4,) and set(saved.keys()) == set(SCENE_KEYS)
    assert torch.equal(env.observation(), td["observation"])
    g = torch.Generator().manual_seed(1)
    actions = [torch.rand(4, 4, generator=g) * 2 - 1 for _ in range(2)]

    def play():
        out = []
        for action in actions:
            out.append(env.step(TensorDict({"action": action}, [4]))["next"].clone())
        return out

    first = play()
    assert not torch.equal(env.get_state()["t"], saved["t"])
    probe = env.get_state()
    probe["position"].add_(1.0)  # get_state returns copies: this changes nothing in the env
    assert not torch.equal(env.get_state()["position"], probe["position"])
    env.set_state(saved)
    assert_same_state(env.get_state(), reference)
    saved["z"].add_(0.5)  # set_state copies too: changing its argument afterwards changes nothing
    assert_same_state(env.get_state(), reference)
    assert torch.equal(env.observation(), td["observation"])
    again = play()  # the task is deterministic given the state: the same steps again
    for a, b in zip(first, again):
        for key in ("observation", "reward", "done", "success", "collision", "n_via", "path_inside"):
            assert torch.equal(a[key], b[key]), key
    # a state from another environment of the cell continues there exactly
    other = cell(4)
    other.set_state(reference)
    assert torch.equal(other.observation(), td["observation"])
    assert torch.equal(
        other.step(TensorDict({"action": actions[0]}, [4]))["next", "observation"], first[0]["observation"]
    )


# -- bad input -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"candidates": 0}, r"planner\.candidates \(0\) must be an integer >= 1"),
        ({"candidates": 8, "elites": 9}, r"planner\.elites \(9\) must be <= planner\.candidates \(8\)"),
        ({"kept_elites": 13}, r"planner\.kept_elites \(13\) must be <= planner\.elites \(12\)"),
        ({"momentum": 1}, r"planner\.momentum \(1\) must lie in \[0, 1\)"),
        ({"init_std": 0.0}, r"planner\.init_std \(0\.0\) must be a positive number"),
        ({"horizon": 2.5}, r"planner\.horizon \(2\.5\) must be an integer >= 1"),
        ({"receding": "yes"}, r"planner\.receding \('yes'\) must be true or false"),
    ],
)
def test_bad_planner_settings_name_the_field(fields, message):
    with pytest.raises(ValueError, match=message):
        PlannerConfig(**fields)


def test_planner_config_from_config_reads_the_section_and_refuses_unknown_fields():
    cfg = OmegaConf.create({"planner": {"candidates": 8, "elites": 4, "kept_elites": 1, "receding": False}})
    config = PlannerConfig.from_config(cfg)
    assert (config.candidates, config.elites, config.receding, config.horizon) == (8, 4, False, 6)
    with pytest.raises(ValueError, match=r"unknown planner field\(s\) \['candidate'\]; valid fields: \["):
        PlannerConfig.from_config(OmegaConf.create({"planner": {"candidate": 8}}))


def test_bad_states_and_action_sequences_raise_clear_errors():
    env = cell(4)
    state = scenes(env, 0)
    with pytest.raises(ValueError, match=r"actions must be a tensor of shape \[4, H, 4\], got \(4, 3\)"):
        env.simulate(state, torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"actions must be a tensor of shape \[4, H, 4\], got \(3, 2, 4\)"):
        env.simulate(state, torch.zeros(3, 2, 4))
    with pytest.raises(ValueError, match=r"actions must be a tensor of shape \[4, H, 4\], got list"):
        env.simulate(state, [[0.0] * 4])
    with pytest.raises(ValueError, match=r"state must have batch \[4\], got \[2\]"):
        env.set_state(state[:2])
    with pytest.raises(ValueError, match=r"missing \['z', 'n_via'\]"):
        env.set_state(state.exclude("z", "n_via"))
    with pytest.raises(ValueError, match=r"missing \['z'\]"):
        env.simulate(state.exclude("z"), torch.zeros(4, 2, 4))
    with pytest.raises(TypeError, match="state must be a TensorDict from get_state"):
        env.set_state(state.to_dict())
    with pytest.raises(ValueError, match=r"init must have shape \[4, 6, 4\], got \[4, 5, 4\]"):
        plan(env, state, PlannerConfig(**MODERATE), init=torch.zeros(4, 5, 4))
    assert_same_state(env.get_state(), state)  # nothing was changed by the refused calls


# -- path similarity -----------------------------------------------------------------------------------------
def test_path_similarity_of_the_nominal_motion_and_of_a_collision():
    env = cell(8)
    env.set_seed(1)
    env.reset()
    env.set_obstacle(torch.tensor([50.0, 50.0]))  # out of the way: the zero action runs to the goal
    n_samples, threshold = env.config.n_samples, env.threshold
    for _ in range(4):
        nxt = env.step(TensorDict({"action": torch.zeros(8, 4)}, [8]))["next"]
        assert not nxt["collision"].any()
        assert (nxt["path_points"] == n_samples).all()
        # the nominal motion stays inside the 95 % band (measured: Mahalanobis distance <= 0.8 of 2.45)
        assert (nxt["path_inside"] == 1.0).all()
        assert (nxt["path_mahalanobis"] >= 0).all() and (nxt["path_mahalanobis"] < threshold**0.5).all()
        if nxt["done"].all():
            break
    assert nxt["success"].all()

    # with the obstacle where the scenes put it, the nominal motion hits it: the path ends at the first hit
    env.set_seed(1)
    env.reset()
    nxt = env.step(TensorDict({"action": torch.zeros(8, 4)}, [8]))["next"]
    assert nxt["collision"].all()
    points = nxt["path_points"].reshape(-1)
    assert (points >= 1).all() and (points < n_samples).all()
    for i in range(8):
        snapshot = env.snapshot(i)  # the particle stopped at the sample point that hit
        stop = int(torch.nonzero(snapshot["segment_t"] == snapshot["t"])[0])
        assert points[i] == stop + 1
    assert ((nxt["path_inside"] >= 0) & (nxt["path_inside"] <= 1)).all()


def test_path_similarity_stays_a_share_under_random_actions():
    env = cell(16)
    env.set_seed(2)
    td = env.reset()
    g = torch.Generator().manual_seed(2)
    inside = []
    for _ in range(6):
        td["action"] = torch.rand(16, 4, generator=g) * 2 - 1
        transition, td = env.step_and_maybe_reset(td)
        nxt = transition["next"]
        share = nxt["path_inside"]
        assert ((share >= 0) & (share <= 1)).all() and (nxt["path_mahalanobis"] >= 0).all()
        assert ((nxt["path_points"] >= 1) & (nxt["path_points"] <= env.config.n_samples)).all()
        inside.append(share)
    inside = torch.cat(inside)
    assert (inside < 1).any() and (inside > 0).any()  # random via points leave the band, and not always


# -- run_episodes ------------------------------------------------------------------------------------------------
def test_run_episodes_records_episodes_cut_off_at_max_steps_as_unfinished_failures():
    env = cell(6)
    # the slowest segments cannot finish the motion in one macro step: every episode is cut off
    episodes = run_episodes(env, constant(SLOW), seed=5, max_steps=1)
    assert set(episodes) == {*EPISODE_FIELDS, "env", "ordinal"}
    assert episodes["env"].tolist() == list(range(6)) and episodes["ordinal"].tolist() == [0] * 6
    assert episodes["unfinished"].tolist() == [1.0] * 6
    assert episodes["success"].tolist() == [0.0] * 6 and episodes["collision"].tolist() == [0.0] * 6
    assert episodes["episode_length"].tolist() == [1.0] * 6

    # mixed: the nominal motion ends (here: hits the obstacle) in the even envs, the slow one runs on in the odd
    actions = torch.zeros(6, 4)
    actions[1::2] = SLOW
    episodes = run_episodes(env, constant(actions), seed=5, max_steps=3)
    assert episodes["env"].tolist() == list(range(6))  # one record per env, in env order, the first episode
    assert episodes["unfinished"].tolist() == [0.0, 1.0] * 3
    assert episodes["episode_length"].tolist() == [1.0, 3.0] * 3
    ended = episodes["success"] + episodes["collision"]
    assert ended.tolist() == [1.0, 0.0] * 3  # an unfinished episode is neither: a failure


# -- planner_test: the cached planner on the test scenes ------------------------------------------------------
def compose_cell(tmp_path: Path, **changes):
    settings = {
        "dataset": "angle",
        "eval.test_episodes": 4,
        "eval.max_episode_steps": 10,
        **TINY_PLANNER,
        "plan_cache_dir": tmp_path / "plans",
        **changes,
    }
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("train", overrides=[f"{key}={value}" for key, value in settings.items()])


def test_planner_test_plans_the_test_scenes_once_and_reads_them_back_from_its_cache(tmp_path, monkeypatch):
    calls = []
    real = trainers.plan.plan_episodes

    def counted(*args, **kwargs):
        calls.append(kwargs["seed"])
        return real(*args, **kwargs)

    monkeypatch.setattr(trainers.plan, "plan_episodes", counted)
    cfg = compose_cell(tmp_path)
    first = planner_test(cfg)
    assert calls == [cfg.eval.test_seed] and len(first["episode_return"]) == 4
    assert len(list((tmp_path / "plans").glob("*.pt"))) == 1
    # the test scenes themselves: the same episodes as planning them directly
    env = make_env(cfg, num_envs=4, seed=cfg.eval.test_seed)
    direct = real(env, PlannerConfig.from_config(cfg), seed=cfg.eval.test_seed, max_steps=10)
    for key in (*EPISODE_FIELDS, "env"):
        assert torch.equal(direct[key], first[key]), key

    # the same cell, scenes and settings: from the cache, identical, without planning
    def refuse(*args, **kwargs):
        raise AssertionError("planned again although the plan was cached")

    monkeypatch.setattr(trainers.plan, "plan_episodes", refuse)
    second = planner_test(compose_cell(tmp_path))
    assert set(second) == set(first)
    assert all(torch.equal(second[key], first[key]) for key in first)

    # other scenes or other planner settings are planned (and cached) anew
    monkeypatch.setattr(trainers.plan, "plan_episodes", counted)
    other_scenes = planner_test(compose_cell(tmp_path, **{"eval.test_seed": 7}))
    assert calls == [cfg.eval.test_seed, 7]
    assert not torch.equal(other_scenes["episode_return"], first["episode_return"])
    planner_test(compose_cell(tmp_path, **{"planner.seed": 1}))
    assert len(calls) == 3 and len(list((tmp_path / "plans").glob("*.pt"))) == 3
    # no cache directory: planned every time, nothing written
    planner_test(compose_cell(tmp_path, plan_cache_dir="null"))
    planner_test(compose_cell(tmp_path, plan_cache_dir="null"))
    assert len(calls) == 5 and len(list((tmp_path / "plans").glob("*.pt"))) == 3


def test_plan_cli_prints_the_test_table_of_a_cell(tmp_path):
    settings = {**TINY_PLANNER, "eval.test_episodes": 4, "plan_cache_dir": tmp_path / "plans"}
    command = [
        sys.executable,
        "-m",
        "trainers.plan",
        "dataset=angle",
        "mp=vmp",
        "phase=relu",
        "planner.receding=false",
        *(f"{key}={value}" for key, value in settings.items()),
    ]
    # run where it writes nothing but its cache (it made a runs/<cell>/<time>/ directory per call, an audit found)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert not list(cwd.iterdir())
    out = result.stdout
    assert "| metric | angle, vmp relu, planner (open loop) |" in out
    for row in ("r", "r_sim", "success rate", "number of via points", "path inside band", "unfinished"):
        assert f"| {row} |" in out, row
    assert "| planner r |" not in out and "| gap to planner |" not in out  # the planner is the table itself
    assert "4 scenes from seed 2024" in out and "ms per scene" in out
    assert len(list((tmp_path / "plans").glob("*.pt"))) == 1


# -- planner_data: the planner's transitions as prior data ------------------------------------------------------
def test_planner_data_fills_the_last_rows_of_every_batch_and_is_cloned_on(tmp_path, monkeypatch):
    data_settings = {"planner_data.scenes": 4, "planner_data.ratio": 0.25, "optim.batch_size": 16}
    cfg = compose_cell(tmp_path, **data_settings, **{"planner_data.bc_weight": 1.0})
    assert batch_split(cfg) == (12, 4)
    assert batch_split(compose_cell(tmp_path)) == (256, 0)  # off by default: no planner rows

    seed = cfg.seed + cfg.planner_data.seed_offset
    data = planner_data.planner_transitions(cfg, seed=seed)
    assert data.batch_dims == 1 and data["next", "done"].sum() == 4  # every scene's episode, to its end
    env = make_env(cfg, num_envs=4, seed=seed)
    env.set_seed(seed)
    assert torch.equal(data["observation"][:4], env.reset()["observation"])  # the scenes of that seed
    # cached: the same transitions again without planning
    monkeypatch.setattr(planner_data, "PlannerPolicy", None)
    again = planner_data.planner_transitions(cfg, seed=seed)
    assert all(torch.equal(again[key], data[key]) for key in planner_data.SAC_KEYS)

    # the online buffer's rows are marked: every batch is 12 of them, then 4 of the planner's
    online = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=12)
    marked = data.select(*planner_data.SAC_KEYS).clone()
    marked["observation"] = torch.full_like(marked["observation"], 99.0)
    online.extend(marked)
    sample, planner_rows = planner_data.make_batch_sampler(cfg, online, torch.device("cpu"))
    batch = sample()
    assert planner_rows == 4 and batch.batch_size == (16,)
    assert (batch["observation"][:12] == 99.0).all() and (batch["observation"][12:] != 99.0).all()

    # behaviour cloning on those rows: loss_bc, the last of LOSS_KEYS, is > 0 with a weight and 0 without
    assert len(LOSS_KEYS) == 6 and LOSS_KEYS[-1] == "loss_bc"
    small = {"network.hidden_sizes": "[16,16]"}
    for weight, positive in ((1.0, True), (0.0, False)):
        cfg = compose_cell(tmp_path, **data_settings, **small, **{"planner_data.bc_weight": weight})
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target_updater = make_loss(cfg, actor, critic)
        update = make_update(cfg, loss, make_optimizer(cfg, loss), target_updater, planner_rows=planner_rows)
        values = update(batch.clone())
        assert values.shape == (6,) and torch.isfinite(values).all()
        assert (values[-1] > 0) == positive, weight


def test_pretraining_on_planner_data_clones_the_planners_actions(tmp_path):
    """planner_data.pretrain_steps: SAC steps with behaviour cloning on planner batches alone, before any env
    step; the actor's mode moves onto the planner's actions (MSE at most a third of the untrained actor's)."""
    settings = {
        "planner_data.scenes": 4,
        "optim.batch_size": 16,
        "network.hidden_sizes": "[32,32]",
        "planner_data.pretrain_bc_weight": 10.0,
        "optim.lr": 3e-3,  # a few hundred steps suffice to fit the few planner transitions
    }
    data = None
    errors = {}
    for steps in (0, 300):
        cfg = compose_cell(tmp_path, **settings, **{"planner_data.pretrain_steps": steps})
        env = make_env(cfg, num_envs=4, seed=0)
        torch.manual_seed(0)
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target_updater = make_loss(cfg, actor, critic)
        values = planner_data.pretrain(
            cfg, loss, make_optimizer(cfg, loss), target_updater, torch.device("cpu")
        )
        assert (values is None) == (steps == 0)
        if data is None:
            data = planner_data.planner_transitions(cfg, seed=cfg.seed + cfg.planner_data.seed_offset)
        with torch.no_grad():
            mode = torch.tanh(actor.module[0](data.select("observation").clone())["loc"])
        errors[steps] = (mode - data["action"]).square().sum(-1).mean().item()
    assert errors[300] < errors[0] / 3, errors


def test_receding_plans_do_not_depend_on_resets_elsewhere_in_the_batch():
    """A scene's re-plan uses replan_iterations whether or not another environment of the batch just reset."""
    config = PlannerConfig(**MODERATE, receding=True)
    env = cell(2)
    env.set_seed(3)
    td = env.reset()
    policy = trainers.plan.PlannerPolicy(env, config)
    calls = []
    original = trainers.plan.plan

    def logged(env_, state, config_, *, init=None, iterations=None):
        # a fresh plan (plan_from_starts) runs the config's iterations, a warm re-plan says how many
        calls.append((state.batch_size[0], iterations, iterations is None))
        return original(env_, state, config_, init=init, iterations=iterations)

    trainers.plan.plan = logged
    try:
        for _ in range(8):
            _, td = env.step_and_maybe_reset(policy(td))
    finally:
        trainers.plan.plan = original
    # every warm re-plan runs replan_iterations, whatever else was planned in the same call
    assert calls, "the policy never planned"
    for _, iterations, cold in calls:
        assert cold or iterations == config.replan_iterations
    assert any(cold for *_, cold in calls[1:]), (
        "no environment reset during the rollout: the test proves nothing"
    )


def test_zero_iterations_are_rejected():
    with pytest.raises(ValueError, match=r"planner\.replan_iterations \(0\) must be an integer >= 1"):
        PlannerConfig(replan_iterations=0)
    env = cell(1)
    with pytest.raises(ValueError, match=r"iterations \(0\) must be an integer >= 1"):
        plan(env, scenes(env, 0), PlannerConfig(**MODERATE), iterations=0)


def test_multi_start_plans_are_at_least_as_good_as_the_single_start_one():
    """dt_starts runs one CEM per start and keeps the best per scene: never worse than its first start alone."""
    env = cell(8)
    state = scenes(env, 5)
    single = PlannerConfig(**MODERATE, horizon=10)
    multi = PlannerConfig(**MODERATE, horizon=10, dt_starts=(0.0, -0.8))
    r_single = env.simulate(state, trainers.plan.plan_from_starts(env, state, single))["return"]
    r_multi = env.simulate(state, trainers.plan.plan_from_starts(env, state, multi))["return"]
    assert (r_multi >= r_single - ATOL).all()
    with pytest.raises(ValueError, match=r"planner\.dt_starts .* numbers in \[-1, 1\]"):
        PlannerConfig(dt_starts=(2.0,))
    with pytest.raises(ValueError, match=r"planner\.dt_starts"):
        PlannerConfig(dt_starts=())
