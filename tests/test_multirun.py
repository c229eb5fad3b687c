"""Several runs in one process (trainers.multirun, trainers.train.train_many): the stacked, vmapped gradient
step equals each run's own step, and every run's directory is a plain single run's (resumable alone)."""

import copy
from pathlib import Path

import pytest
import torch
from conftest import TINY_PLANNER
from test_train import cli, compose_tiny, tiny_preset  # noqa: F401  (tiny_preset: a fixture)

import trainers.multirun
from trainers import checkpoint as ckpt
from trainers import factory
from trainers.multirun import StackedSAC, check_batchable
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
        assert seen == {torch.bfloat16 if matmul_dtype == "bfloat16" else torch.float32}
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
    """``hydra/launcher=batched``: 4 jobs in groups of 3 and 1, each in its own sweep directory with its test."""
    sweep = tmp_path / "sweep"
    done = cli(
        "-m",
        "preset=tiny",
        tiny_preset,
        "hydra/launcher=batched",
        "hydra.launcher.runs_per_process=3",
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
    """``resume=<sweep dir> hydra/launcher=batched``: the sweep's runs continue together to a larger budget."""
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
