"""Several runs in one process (trainers.multirun, trainers.train.train_many): the stacked, vmapped gradient
step equals each run's own step, the stacked policy each run's own actor, and every run's directory is a plain
single run's (resumable alone), also when runs of one cell collect through one environment."""

import copy
import shutil
from pathlib import Path

import pytest
import torch
from conftest import TINY_PLANNER
from tensordict import TensorDict
from test_train import cli, compose_tiny, tiny_preset  # noqa: F401  (tiny_preset: a fixture)
from torchrl.envs.utils import ExplorationType, set_exploration_type

import trainers.multirun
from trainers import checkpoint as ckpt
from trainers import factory
from trainers.episodes import run_episodes
from trainers.multirun import StackedPolicy, StackedSAC, check_batchable, collection_groups
from trainers.train import train, train_many


def _zero_noise(shape, dtype, device):
    return torch.zeros(shape, dtype=dtype, device=device)


@pytest.mark.parametrize(("matmul_dtype", "tol"), [("float32", 1e-5), ("bfloat16", 1e-2)])
def test_stacked_step_equals_each_runs_own_step(monkeypatch, matmul_dtype, tol):
    """With the policy's sampling noise fixed (zero), K stacked steps give every run the parameters its own
    single-run step gives (float32: atol 1e-5 after 3 steps; bfloat16 products under the vmap: within 1e-2,
    their rounding), for runs of different cells and seeds."""
    monkeypatch.setattr(torch.distributions.normal, "_standard_normal", _zero_noise)
    monkeypatch.setattr(trainers.multirun, "_standard_normal", _zero_noise)
    # the tiny batches (16 rows) below MatmulDtypeMLP's float32 floor would not exercise the bfloat16 products
    monkeypatch.setitem(factory.MatmulDtypeMLP.__init__.__kwdefaults__, "min_rows", 1)
    dtype = {"network.matmul_dtype": matmul_dtype}
    cells = [compose_tiny(seed=0, **dtype), compose_tiny(seed=1, mp="promp", phase="linear", **dtype)]
    losses, actors, singles, batches = [], [], [], []
    for k, cfg in enumerate(cells):
        env = factory.make_env(cfg, num_envs=4, seed=k)
        torch.manual_seed(k)
        actor, critic = factory.make_sac_agent(cfg, env, torch.device("cpu"))
        loss, updater = factory.make_loss(cfg, actor, critic)
        losses.append(loss)
        actors.append(actor)
        single = copy.deepcopy(loss)
        singles.append(
            (
                single,
                factory.make_update(
                    cfg, single, factory.make_optimizer(cfg, single), type(updater)(single, tau=cfg.loss.tau)
                ),
            )
        )
        batches.append(env.rollout(4, break_when_any_done=False).reshape(-1).exclude("loc", "scale"))
    # the dtypes the actor's products run in under the stacked step's vmap (the critics', fused, are baddbmm)
    seen, linear = set(), torch.nn.functional.linear

    def recording_linear(x, weight, bias=None):
        seen.add(weight.dtype)
        return linear(x, weight, bias)

    monkeypatch.setattr(torch.nn.functional, "linear", recording_linear)
    stacked = StackedSAC(losses, actors, lr=cells[0].optim.lr, tau=cells[0].loss.tau)
    for _ in range(3):
        seen.clear()
        stats = stacked.update(torch.stack(batches))
        # the hidden layers' products in bfloat16, the input and output layers' in float32 (MatmulDtypeMLP)
        assert seen == ({torch.bfloat16, torch.float32} if matmul_dtype == "bfloat16" else {torch.float32})
        for k, (_single, update) in enumerate(singles):
            expected = update(batches[k])
            torch.testing.assert_close(stats[k], expected, atol=tol, rtol=tol)
    for k, (single, _) in enumerate(singles):
        mine, theirs = losses[k].state_dict(), single.state_dict()
        assert mine.keys() == theirs.keys()
        for key in theirs:
            torch.testing.assert_close(mine[key], theirs[key], atol=tol, rtol=tol, msg=key)
        # the actor the run's collector acts with reads the stacked parameters, and saves them
        actor_state = actors[k].state_dict()
        assert actor_state.keys() == single.actor_network_params.flatten_keys().keys()
        for name, value in actor_state.items():
            torch.testing.assert_close(
                value,
                single.actor_network_params.flatten_keys()[name],
                **({} if matmul_dtype == "float32" else {"atol": tol, "rtol": tol}),
            )


def test_runs_in_one_process_write_single_runs(tmp_path: Path):
    """Two cells trained together: each directory holds the single-run checkpoint and logs, and one of them
    continues alone (plain train(), its optimizer state sliced from the shared one) to a larger budget."""
    cells = [compose_tiny(seed=0), compose_tiny(seed=1, phase="linear")]
    dirs = [tmp_path / "a", tmp_path / "b"]
    results = train_many(list(zip(cells, dirs)))
    assert all(result is not None for result in results)
    for cfg, run_dir in zip(cells, dirs):
        state = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT)
        assert state["frames"] == cfg.collector.total_frames and state["tested"]
        # each tensor saved in storage of its own: a view would have written every run's stacked weights
        for value in [*state["actor"].values(), *state["loss"].values()]:
            assert value.untyped_storage().nbytes() == value.numel() * value.element_size()
        steps = [
            int(line.split(",")[0])
            for line in (run_dir / "logs/scalars/train/env_steps_per_s.csv").read_text().split()
        ]
        assert steps == list(range(cfg.logger.interval, cfg.collector.total_frames + 1, cfg.logger.interval))
        assert (run_dir / "test.md").is_file()
    longer = compose_tiny(seed=1, phase="linear", **{"collector.total_frames": 80})
    longer.resume = str(dirs[1])
    train(longer, dirs[1])
    assert ckpt.load_checkpoint(dirs[1] / ckpt.CHECKPOINT)["frames"] == 80


def test_runs_that_cannot_share_a_step_are_refused():
    with pytest.raises(ValueError, match=r"these differ: optim\.lr"):
        check_batchable([compose_tiny(), compose_tiny(**{"optim.lr": 1e-3})])
    with pytest.raises(ValueError, match=r"network\.hidden_sizes"):
        check_batchable([compose_tiny(), compose_tiny(**{"network.hidden_sizes": "[8,8]"})])
    check_batchable([compose_tiny(), compose_tiny(seed=3, mp="promp", phase="sigmoid", dataset="angle")])
    with_data = {"planner_data.scenes": 2, "planner_data.bc_weight": 1.0}
    with pytest.raises(ValueError, match=r"planner_data\.bc_weight"):
        check_batchable([compose_tiny(**with_data), compose_tiny(seed=1, **with_data)])


def test_runs_with_planner_data_train_together(tmp_path: Path):
    """RLPD-style planner data in one process: every run draws the last rows of each batch from its own
    planner buffer (its seed's scenes), the stacked step trains on them, and each run finishes and tests.
    Pretrained runs (planner_data.pretrain_steps) hand their optimizer's moments to the stacked step."""
    data = {
        "planner_data.scenes": 2,
        "planner_data.ratio": 0.5,
        "planner_data.pretrain_steps": 3,
        **TINY_PLANNER,
        "plan_cache_dir": str(tmp_path),
    }
    cells = [compose_tiny(seed=0, **data), compose_tiny(seed=1, phase="linear", **data)]
    check_batchable(cells)
    results = train_many(list(zip(cells, [tmp_path / "a", tmp_path / "b"])))
    assert all(result is not None for result in results)
    assert len(list(tmp_path.glob("transitions-*.pt"))) == 2  # one data set per run's scene seed, cached
    for run_dir in (tmp_path / "a", tmp_path / "b"):
        saved = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT)
        assert saved["tested"]
        # Adam's step counts: the 3 pretraining steps, then every stacked update (the moments moved over)
        counts = {float(entry["step"]) for entry in saved["optimizer"]["state"].values()}
        assert counts == {3.0 + saved["updates"]}, (counts, saved["updates"])


def test_runs_at_different_steps_are_not_continued_together(tmp_path: Path):
    cells = [compose_tiny(seed=0), compose_tiny(seed=1)]
    train(cells[0], tmp_path / "a")
    with pytest.raises(ckpt.CheckpointError, match="resume them one at a time"):
        train_many([(cells[0], tmp_path / "a"), (cells[1], tmp_path / "b")])


def test_batched_launcher_trains_a_sweep_in_groups(tmp_path: Path, tiny_preset):  # noqa: F811
    """``hydra/launcher=batched``: 4 jobs in groups of 3 and 1, trained in two processes at once, each job in its
    own sweep directory with its test."""
    sweep = tmp_path / "sweep"
    done = cli(
        "-m",
        "preset=tiny",
        tiny_preset,
        "hydra/launcher=batched",
        "hydra.launcher.runs_per_process=3",
        "hydra.launcher.processes=2",
        "seed=0,1",
        "phase=relu,linear",
        f"hydra.sweep.dir={sweep}",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    runs = sorted(path.parent for path in sweep.rglob(ckpt.CHECKPOINT))
    assert len(runs) == 4
    for run in runs:
        state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
        assert (run / "test.csv").is_file() and state["tested"]
        # every run's checkpoint holds its actor (the first run's once lost it to the vmapped loss)
        assert len(state["actor"]) == len(state["collector"]["policy_state_dict"]) > 0


def test_batched_launcher_refuses_runs_that_differ_before_training(tmp_path: Path, tiny_preset):  # noqa: F811
    sweep = tmp_path / "sweep"
    done = cli(
        "-m",
        "preset=tiny",
        tiny_preset,
        "hydra/launcher=batched",
        "optim.lr=1e-3,3e-4",
        f"hydra.sweep.dir={sweep}",
    )
    assert done.returncode != 0
    assert "these differ: optim.lr" in done.stderr
    assert not list(sweep.rglob(ckpt.CHECKPOINT))


def test_a_sweep_is_continued_in_one_process(tmp_path: Path, tiny_preset):  # noqa: F811
    """``resume=<sweep dir> hydra/launcher=batched``: the sweep's runs continue together to a larger budget (and
    with ``runs_per_process=1 processes=2``, each in a process of its own, at the same time)."""
    sweep = tmp_path / "sweep"
    first = cli(
        "-m", "preset=tiny", tiny_preset, "hydra/launcher=batched", "seed=0,1", f"hydra.sweep.dir={sweep}"
    )
    assert first.returncode == 0, first.stderr[-3000:]
    more = cli(f"resume={sweep}", "hydra/launcher=batched", "collector.total_frames=80")
    assert more.returncode == 0, more.stderr[-3000:]
    runs = sorted(path.parent for path in sweep.rglob(ckpt.CHECKPOINT))
    assert len(runs) == 2
    assert all(ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["frames"] == 80 for run in runs)
    apart = cli(
        f"resume={sweep}",
        "hydra/launcher=batched",
        "hydra.launcher.runs_per_process=1",
        "hydra.launcher.processes=2",
        "collector.total_frames=100",
    )
    assert apart.returncode == 0, apart.stderr[-3000:]
    assert all(ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["frames"] == 100 for run in runs)


def test_stacked_policy_acts_as_each_runs_own_actor():
    """Rows [i n, (i + 1) n) of the stacked policy are run i's actor: the same location and scale, and in
    deterministic mode the same action (float32, 1e-6)."""
    cfg, n = compose_tiny(), 5
    env = factory.make_env(cfg, num_envs=n, seed=0)
    actors = []
    for seed in range(3):
        torch.manual_seed(seed)
        actors.append(factory.make_sac_agent(cfg, env, torch.device("cpu"))[0])
    params = TensorDict.from_modules(*actors)  # [3, ...]
    policy = StackedPolicy(actors[0], params)
    observation = torch.randn(3 * n, env.observation_spec["observation"].shape[-1])
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        with set_exploration_type(mode), torch.no_grad():
            stacked = policy(TensorDict({"observation": observation}, batch_size=[3 * n]))
            for i, actor in enumerate(actors):
                own = actor(TensorDict({"observation": observation[i * n : (i + 1) * n]}, batch_size=[n]))
                keys = (
                    ("loc", "scale", "action") if mode == ExplorationType.DETERMINISTIC else ("loc", "scale")
                )
                for key in keys:
                    torch.testing.assert_close(
                        stacked[key][i * n : (i + 1) * n], own[key], rtol=1e-6, atol=1e-6
                    )
        assert stacked["action"].abs().max() <= 1.0


def test_stacked_policy_acts_with_the_weights_the_stacked_step_trained():
    """The policy reads views of StackedSAC's stacked actor parameters: after gradient steps it still acts as
    each run's own (updated) actor; a copy of the parameters would act with the initial weights."""
    cfgs = [compose_tiny(seed=seed) for seed in range(2)]
    losses, actors, batches = [], [], []
    for k, cfg in enumerate(cfgs):
        env = factory.make_env(cfg, num_envs=16, seed=k)
        torch.manual_seed(k)
        actor, critic = factory.make_sac_agent(cfg, env, torch.device("cpu"))
        losses.append(factory.make_loss(cfg, actor, critic)[0])
        actors.append(actor)
        rollout = env.rollout(16, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
        batches.append(rollout[torch.randint(rollout.numel(), (16,))])
    stacked = StackedSAC(losses, actors, lr=1e-2, tau=0.005)
    policy = StackedPolicy(actors[0], stacked.params["actor_network_params"].detach())
    observation = torch.randn(4, env.observation_spec["observation"].shape[-1])
    before = policy(TensorDict({"observation": observation}, batch_size=[4]))["loc"].clone()
    for _ in range(5):
        stacked.update(torch.stack(batches))
    with torch.no_grad():
        after = policy(TensorDict({"observation": observation}, batch_size=[4]))["loc"]
        own = torch.cat(
            [
                actors[i](TensorDict({"observation": observation[2 * i : 2 * i + 2]}, [2]))["loc"]
                for i in range(2)
            ]
        )
    assert (after - before).abs().max() > 1e-3  # the steps moved the weights
    torch.testing.assert_close(after, own, rtol=1e-6, atol=1e-6)


def test_collection_groups_are_the_cells():
    cells = [compose_tiny(seed=0), compose_tiny(seed=1, phase="linear"), compose_tiny(seed=2)]
    cells.append(compose_tiny(seed=3, **{"+env.overrides.k_col": 2.0}))
    assert collection_groups(cells) == [[0, 2], [1], [3]]


def test_runs_of_one_cell_collect_together_and_resume_alone_or_together(tmp_path: Path, monkeypatch):
    """Runs [A, B, A] (A, B: cells): the two A runs step one shared environment, every run writes its own
    single-run checkpoint (collector at its own step count), train_many returns each job's own test (in the
    jobs' order, though the runs were regrouped), a grouped run continues alone and the group together."""
    import trainers.train as train_module

    shared = []
    original = train_module._SharedCollector.__init__

    def spy(self, runs, *args, **kwargs):
        shared.append([run.run_dir.name for run in runs])
        original(self, runs, *args, **kwargs)

    monkeypatch.setattr(train_module._SharedCollector, "__init__", spy)
    cells = [compose_tiny(seed=0), compose_tiny(seed=1, phase="linear"), compose_tiny(seed=2)]
    dirs = [tmp_path / "a", tmp_path / "b", tmp_path / "c"]
    results = train_many(list(zip(cells, dirs)))
    assert shared == [["a", "c"]]
    for cfg, run_dir, result in zip(cells, dirs, results):
        state = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT)
        assert state["frames"] == state["collector"]["frames"] == cfg.collector.total_frames
        assert state["tested"]
        # the returned test is this run's: its checkpointed actor replays the same episodes
        env = factory.make_env(cfg, num_envs=cfg.eval.test_episodes, seed=cfg.eval.test_seed)
        actor, _ = factory.make_sac_agent(cfg, env, torch.device("cpu"))
        actor.load_state_dict(state["actor"])
        replay = run_episodes(env, actor, seed=cfg.eval.test_seed, max_steps=cfg.eval.max_episode_steps)
        torch.testing.assert_close(replay["episode_return"], result["episode_return"])
    longer = {"collector.total_frames": 80}
    alone = compose_tiny(seed=2, **longer)
    alone.resume = str(dirs[2])
    train(alone, dirs[2])
    assert ckpt.load_checkpoint(dirs[2] / ckpt.CHECKPOINT)["frames"] == 80
    # the group continued together: a and a copy of it, both at step 60, to 80
    shutil.copytree(dirs[0], tmp_path / "e")
    group = [(compose_tiny(seed=0, **longer), run_dir) for run_dir in (dirs[0], tmp_path / "e")]
    for cfg, run_dir in group:
        cfg.resume = str(run_dir)
    train_many(group)
    assert shared[-1] == ["a", "e"]
    for _, run_dir in group:
        state = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT)
        assert state["frames"] == state["collector"]["frames"] == 80
        steps = [
            int(line.split(",")[0])
            for line in (run_dir / "logs/scalars/train/env_steps_per_s.csv").read_text().split()
        ]
        assert steps == list(range(20, 81, 20))  # every row once, across the resume


def test_batched_launcher_refuses_bad_group_sizes():
    from trainers.launcher import BatchedLauncher

    with pytest.raises(ValueError, match=r"hydra\.launcher\.processes: a positive integer, got 0"):
        BatchedLauncher(processes=0)
    with pytest.raises(ValueError, match=r"hydra\.launcher\.runs_per_process: a positive integer, got True"):
        BatchedLauncher(runs_per_process=True)


def test_a_failed_group_stops_the_groups_not_yet_started():
    """At most `workers` groups run at once and, after the first failure, none starts: an executor queues one
    item beyond its workers that cancelling no longer stops (a whole group trained after a failure)."""
    import concurrent.futures
    import threading
    import time

    from trainers.launcher import run_at_most

    started, lock = [], threading.Lock()

    def group_fn(group, workers):
        with lock:
            started.append(group)
        time.sleep(0.05 if group != "b" else 0.01)
        if group == "b":
            raise RuntimeError("group b failed")

    items = [(0, "a"), (1, "b"), (2, "c"), (3, "d")]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        with pytest.raises(RuntimeError, match="group b failed"):
            run_at_most(pool, 2, items, group_fn)
    assert started == ["a", "b"]
    # without failures every group runs
    started.clear()
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        run_at_most(pool, 2, [(0, "a"), (1, "c"), (2, "d")], group_fn)
    assert sorted(started) == ["a", "c", "d"]


def test_a_run_that_diverges_between_checks_is_named(tmp_path, monkeypatch):
    """A group's run whose policy went NaN after its last log row: the environment refuses the actions
    before any row or save would check, and its message names no run; the error names the diverged one."""
    original, steps = trainers.multirun.StackedSAC.update, [0]

    def update(self, batch):
        out = original(self, batch)
        steps[0] += 1
        if steps[0] == 30:  # between the rows of steps 40 and 60: run 1's actor diverges
            with torch.no_grad():
                for leaf in self.params["actor_network_params"].values(True, True):
                    leaf[1].fill_(float("nan"))
        return out

    monkeypatch.setattr(trainers.multirun.StackedSAC, "update", update)
    jobs = [(compose_tiny(seed=i, **{"collector.total_frames": 80}), tmp_path / f"r{i}") for i in range(3)]
    with pytest.raises(
        FloatingPointError, match=r"r1: parameters not finite .* nothing was saved after step 40"
    ):
        train_many(jobs)
