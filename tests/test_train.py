"""The trainer end to end: the real CLI on every MP x phase cell, logged metric names, exactly-once logging
across SIGKILL and resume, reproducibility, checkpoints, and bad overrides that fail before training.

Runs are tiny (tens of steps, 16-unit networks, the generated l-shape demonstrations) so the whole file takes
about a minute on two cores; what they check is behaviour, not learning.
"""

import itertools
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_PLANNER
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

from trainers import checkpoint as ckpt
from trainers.config import CONFIG_DIR
from trainers.evaluate import EXTRA_ROWS, GAP_ROWS, TEST_ROWS
from trainers.factory import LOSS_KEYS, compiler_available
from trainers.train import train

ROOT = Path(__file__).resolve().parent.parent
#: a tiny cell: every part of the loop runs (random steps, updates, rows, eval, checkpoints, the test)
TINY = {
    "dataset": "lshape",
    "env.num_envs": 2,
    "network.hidden_sizes": "[16,16]",
    "optim.batch_size": 16,
    "collector.total_frames": 60,
    "collector.init_random_frames": 20,
    "replay_buffer.size": 1000,
    "logger.interval": 20,
    "logger.progress_bar": "false",
    "checkpoint.interval": 20,
    "eval.interval": 60,
    "eval.episodes": 4,
    "eval.max_episode_steps": 10,
    "eval.test_episodes": 4,
    # the reference planner of the test's gap rows, shrunk; its cache goes under tmp_path where a test plans
    **TINY_PLANNER,
    "plan_cache_dir": "null",
}


def overrides(**changes) -> list[str]:
    return [f"{key}={value}" for key, value in {**TINY, **changes}.items()]


@pytest.fixture(scope="module")
def tiny_preset(tmp_path_factory) -> str:
    """A config directory holding ``preset=tiny`` (TINY as a file), for the CLI's ``hydra.searchpath``.

    A preset keeps the sweep's directory names short: ``mp=vmp,phase=relu,preset=tiny``.
    """
    root = tmp_path_factory.mktemp("configs")
    (root / "preset").mkdir()
    settings = OmegaConf.to_yaml(
        OmegaConf.from_dotlist(
            [o for o in overrides(plan_cache_dir=root / "plans") if not o.startswith("dataset=")]
        )
    )
    defaults = f"defaults:\n  - override /dataset: {TINY['dataset']}\n"
    (root / "preset" / "tiny.yaml").write_text(f"# @package _global_\n{defaults}{settings}")
    return f"hydra.searchpath=[file://{root}]"


def documented_metrics() -> dict[str, list[str]]:
    """prefix -> metric names, from the metric table of docs/training.md."""
    table = {}
    for name, prefixes in re.findall(
        r"^\| `(\w+)` \| ([a-z, ]+) \|", (ROOT / "docs/training.md").read_text(), re.M
    ):
        for prefix in prefixes.split(", "):
            table.setdefault(prefix, []).append(name)
    return table


def read_csv(path: Path) -> list[tuple[int, float]]:
    return [(int(s), float(v)) for s, v in (line.split(",") for line in path.read_text().splitlines())]


def cli(*args, timeout=240, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "trainers.train", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )


def compose_tiny(**changes):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("train", overrides=overrides(**changes))


# -- the CLI -----------------------------------------------------------------------------------------------
def test_documentation_lists_the_logged_metrics():
    table = documented_metrics()
    assert set(table) == {"train", "eval", "test"}
    assert {"episode_return", "r_sim", "r_speed", "r_goal", "r_col", "success_rate"} <= set(table["eval"])
    assert {"loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy", "env_steps_per_s"} <= set(
        table["train"]
    )


def test_cli_sweep_trains_every_mp_phase_cell_and_logs_the_documented_metrics(tmp_path, tiny_preset):
    sweep = tmp_path / "sweep"
    result = cli(
        "-m",
        "mp=promp,vmp",
        "phase=linear,relu,sigmoid,exp",
        "preset=tiny",
        tiny_preset,
        f"hydra.sweep.dir={sweep}",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = documented_metrics()
    for mp in ("promp", "vmp"):
        for phase in ("linear", "relu", "sigmoid", "exp"):
            run = sweep / f"mp={mp},phase={phase},preset=tiny"  # named after the cell's overrides
            state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
            assert (
                state["frames"] == 60 and state["updates"] == 40
            )  # one update per step after 20 random ones
            assert state["config"]["mp"]["name"] == mp and state["config"]["phase"]["name"] == phase
            # its own messages in its own train.log (every run's was empty: the trainer printed, and torchrl's
            # logger does not propagate), the test table included
            log = (run / "train.log").read_text()
            assert f"/ {mp} / {phase} phase, seed 0: starting step 0 of 60 -> {run}" in log
            assert "[torchrl][INFO] - Initialized" in log and "| metric |" in log
            assert log.count("starting step") == 1
            scalars = run / "logs" / "scalars"
            for prefix, names in metrics.items():
                for name in names:
                    rows = read_csv(scalars / prefix / f"{name}.csv")
                    assert rows, f"{run.name}: {prefix}/{name} is empty"
                    assert all(torch.isfinite(torch.tensor(v)) for _, v in rows), f"{prefix}/{name}"
            # and the other way round: every logged train/ and eval/ curve is in the table (test/ rows are
            # the test table's, documented below it)
            for prefix in ("train", "eval"):
                logged = {path.stem for path in (scalars / prefix).glob("*.csv")}
                assert logged <= set(metrics[prefix]), (
                    f"{prefix}/ undocumented: {logged - set(metrics[prefix])}"
                )
            assert [s for s, _ in read_csv(scalars / "train" / "updates_per_s.csv")] == [20, 40, 60]
            if phase == "linear":  # the linear phase ignores the speed action: no speed penalty, ever
                assert all(v == 0.0 for _, v in read_csv(scalars / "eval" / "r_speed.csv"))
            table = (run / "test.csv").read_text().splitlines()
            assert [row.split(",")[0] for row in table[1:]] == [*TEST_ROWS, *EXTRA_ROWS, *GAP_ROWS]
            assert {row.split(",")[-1] for row in table[1:]} == {"4"}  # eval.test_episodes scenes, one each


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["collector.total_frames=-5"], "collector.total_frames (-5) must be an integer >= 1"),
        (["mp=dmp"], "Could not find 'mp/dmp'"),
    ],
)
def test_bad_overrides_fail_before_training_naming_the_field(tmp_path, args, message):
    # one of ours, one of hydra's; tests/test_configs.py covers every field in-process
    result = cli(*args, f"hydra.run.dir={tmp_path / 'run'}", "logger.progress_bar=false", timeout=120)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "run" / ckpt.CHECKPOINT).exists()
    assert not (tmp_path / "run" / "logs").exists()


# -- resume after SIGKILL ------------------------------------------------------------------------------------
def test_resume_after_sigkill_logs_every_step_exactly_once_and_ends_at_the_budget(tmp_path, tiny_preset):
    run, budget = tmp_path / "run", 600
    args = [
        "preset=tiny",
        tiny_preset,
        f"collector.total_frames={budget}",
        "checkpoint.interval=200",
        "eval.interval=200",
    ]
    first = subprocess.Popen(
        [sys.executable, "-m", "trainers.train", *args, f"hydra.run.dir={run}"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    # Kill between checkpoints: the first one (step 200) is written and rows have been logged past it.
    rows = run / "logs" / "scalars" / "train" / "updates_per_s.csv"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and first.poll() is None:
        if (run / ckpt.CHECKPOINT).exists() and rows.exists() and len(rows.read_text().splitlines()) >= 11:
            break
        time.sleep(0.02)
    assert first.poll() is None, f"the run ended before it could be killed: {first.stderr.read()[-2000:]}"
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    assert first.returncode == -signal.SIGKILL
    killed_at = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["frames"]
    assert killed_at == 200
    assert read_csv(rows)[-1][0] > killed_at  # rows the resumed run must not repeat

    second = cli(f"resume={run}")
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"resuming at step {killed_at} of {budget}" in second.stdout

    for path in (run / "logs" / "scalars").rglob("*.csv"):
        steps = [s for s, _ in read_csv(path)]
        assert steps == sorted(set(steps)), f"{path.name}: a step was logged twice or out of order"
    assert [s for s, _ in read_csv(rows)] == list(range(20, budget + 1, 20))
    # the wall clock continues from the checkpoint's count: it rises across the restart
    wall = [v for _, v in read_csv(run / "logs/scalars/train/wall_clock_s.csv")]
    assert len(wall) == budget // 20 and all(b > a for a, b in itertools.pairwise(wall))
    assert ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["wall_clock_s"] >= wall[-1]
    assert [s for s, _ in read_csv(run / "logs/scalars/eval/success_rate.csv")] == [200, 400, 600]
    assert [s for s, _ in read_csv(run / "logs/scalars/test/success_rate.csv")] == [budget]
    state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
    assert state["frames"] == budget and state["updates"] == budget - 20 and state["tested"]
    assert state["replay_buffer"]["size"] == budget  # the transitions collected before the kill were kept
    assert (run / ".hydra" / "overrides.yaml").exists() and (run / ".hydra" / "resumed").is_dir()


# -- reproducibility and checkpoints -------------------------------------------------------------------------
LOSSES = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy", "loss_bc")


def first_losses(run: Path) -> list[float]:
    return [read_csv(run / "logs" / "scalars" / "train" / f"{name}.csv")[0][1] for name in LOSSES]


def test_same_seed_gives_the_same_first_losses_and_another_seed_does_not(tmp_path):
    quick = {"collector.total_frames": 40, "eval.interval": 0, "eval.test_at_end": "false"}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        train(compose_tiny(seed=seed, **quick), tmp_path / name)
    assert LOSSES == LOSS_KEYS  # every value a gradient step reports is logged
    assert first_losses(tmp_path / "a") == first_losses(tmp_path / "b")
    assert first_losses(tmp_path / "a") != first_losses(tmp_path / "c")
    assert first_losses(tmp_path / "a")[-1] == 0.0  # no planner data, no behaviour cloning


def _poison_after(monkeypatch, calls_before_nan: int, *, parameters: bool = False) -> None:
    """Make every run's gradient step report a NaN critic loss (or, with ``parameters``, write a NaN into
    its first parameter) from its ``calls_before_nan + 1``-th call on."""
    import trainers.train as train_module

    made = train_module.make_update

    def poisoned_update(cfg, loss, *args, **kwargs):
        update, calls = made(cfg, loss, *args, **kwargs), []

        def step(batch):
            calls.append(1)
            out = update(batch)
            if len(calls) <= calls_before_nan:
                return out
            if parameters:  # a critic's: a NaN actor would stop the environment (it refuses NaN actions)
                critic = next(p for name, p in loss.named_parameters() if "qvalue" in name)
                with torch.no_grad():
                    critic.view(-1)[0] = float("nan")
                return out
            return out.index_fill(0, torch.tensor([1]), float("nan"))

        return step

    monkeypatch.setattr(train_module, "make_update", poisoned_update)


@pytest.mark.parametrize("parameters", [False, True], ids=["nan_loss", "nan_parameter"])
def test_a_run_that_goes_nan_stops_before_it_logs_or_saves_naming_what_and_where(
    tmp_path, monkeypatch, parameters
):
    """Nothing checks a gradient step's numbers as it runs, so a NaN loss (or a NaN parameter from a finite
    loss) must stop the run at the next logged row (or checkpoint), before that row or checkpoint is
    written, with an error naming the run, the loss and the checkpoint to continue from."""
    # updates start after 20 frames, 2 per batch of 2 frames: 40 of them by step 60, 20 by step 40; a NaN
    # parameter written by the 40th leaves every loss logged at step 60 finite
    _poison_after(monkeypatch, 39 if parameters else 20, parameters=parameters)
    run = tmp_path / "run"
    quick = {"collector.total_frames": 80, "eval.interval": 0, "eval.test_at_end": "false"}
    what = "parameters not finite at env step 60" if parameters else "loss_qvalue not finite .* env step 60"
    with pytest.raises(FloatingPointError, match=rf"{what}.*\nnothing was saved .* checkpoint is at step 40"):
        train(compose_tiny(**quick), run)
    assert ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["frames"] == 40
    steps = [step for step, _ in read_csv(run / "logs" / "scalars" / "train" / "env_steps_per_s.csv")]
    assert steps == [20, 40]  # the row of step 60 was not logged


def test_runs_in_one_process_stop_together_at_one_checkpointed_step(tmp_path, monkeypatch):
    """A NaN in one of several runs trained together stops them all before any logs or saves that step, so
    their checkpoints stay at one step and the batch can be resumed together."""
    import trainers.multirun
    from trainers.train import train_many

    stacked_update, calls = trainers.multirun.StackedSAC.update, []

    def second_run_goes_nan(self, batch):
        calls.append(1)
        stats = stacked_update(self, batch).clone()  # [K, len(LOSS_KEYS)]
        if len(calls) > 20:
            stats[1, 1] = float("nan")  # the second run's critic loss
        return stats

    monkeypatch.setattr(trainers.multirun.StackedSAC, "update", second_run_goes_nan)
    quick = {"collector.total_frames": 80, "eval.interval": 0, "eval.test_at_end": "false"}
    cells = [compose_tiny(seed=0, **quick), compose_tiny(seed=1, phase="linear", **quick)]
    dirs = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(FloatingPointError, match=r"b: loss_qvalue not finite") as stopped:
        train_many(list(zip(cells, dirs)))
    assert str(dirs[0]) not in str(stopped.value)  # the healthy run is not blamed
    assert [ckpt.load_checkpoint(d / ckpt.CHECKPOINT)["frames"] for d in dirs] == [40, 40]


def test_memmap_replay_buffer_is_checkpointed_and_resumed(tmp_path):
    memmap = {"replay_buffer.storage": "memmap", "eval.interval": 0, "eval.test_at_end": "false"}
    run = tmp_path / "run"
    train(compose_tiny(**memmap, **{"collector.total_frames": 40}), run)
    assert ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["replay_buffer"]["size"] == 40
    train(compose_tiny(**memmap, **{"collector.total_frames": 60}), run)  # continues in place
    state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
    assert state["frames"] == 60 and state["replay_buffer"]["size"] == 60
    assert (run / "replay_buffer").is_dir()


def test_corrupt_or_mismatched_checkpoints_fail_naming_the_file(tmp_path):
    quick = {"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"}
    run = tmp_path / "run"
    train(compose_tiny(**quick), run)
    path = run / ckpt.CHECKPOINT
    # a resumed run with other networks: the saved weights do not fit
    with pytest.raises(ckpt.CheckpointError, match=re.escape(str(path)) + ": does not match"):
        train(compose_tiny(**quick, **{"network.hidden_sizes": "[8]"}), run)
    path.write_bytes(path.read_bytes()[:1000])  # torn
    with pytest.raises(ckpt.CheckpointError, match=re.escape(str(path)) + ": not a readable checkpoint"):
        ckpt.load_checkpoint(path)
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint there"):
        ckpt.load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_files_load_with_weights_only_and_restore_rng_states(tmp_path):
    path = tmp_path / "state.pt"
    rng = ckpt.get_rng_state()
    expected = torch.rand(3), np.random.rand(2), random.random()  # noqa: NPY002
    ckpt.save_checkpoint({"rng": rng, "weights": torch.arange(4.0)}, path)
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed
    state = ckpt.load_checkpoint(path)  # weights_only=True inside
    ckpt.set_rng_state(state["rng"])
    again = torch.rand(3), np.random.rand(2), random.random()  # noqa: NPY002
    assert torch.equal(expected[0], again[0]) and (expected[1] == again[1]).all() and expected[2] == again[2]
    assert torch.equal(state["weights"], torch.arange(4.0))
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ckpt.CheckpointError, match=re.escape(str(path))):
        ckpt.load_checkpoint(path)


def test_truncate_csv_drops_rows_after_the_checkpoint_and_torn_lines(tmp_path):
    log = tmp_path / "scalars" / "train"
    log.mkdir(parents=True)
    (log / "a.csv").write_text("20,1.0\n40,2.0\n60,3.0\n80,4")  # killed mid-write
    (log / "b.csv").write_text("20,1.0\n40,2.0\n")
    assert ckpt.truncate_csv(tmp_path, 40) == 2
    assert (log / "a.csv").read_text() == "20,1.0\n40,2.0\n"
    assert (log / "b.csv").read_text() == "20,1.0\n40,2.0\n"


def test_a_run_continued_to_a_larger_budget_is_tested_again_at_its_new_end(tmp_path):
    run = tmp_path / "run"
    quick = {"eval.interval": 0, "checkpoint.interval": 40, "plan_cache_dir": tmp_path / "plans"}
    train(compose_tiny(**quick, **{"collector.total_frames": 40}), run)
    assert ckpt.load_checkpoint(run / ckpt.CHECKPOINT)["tested"]
    episodes = train(compose_tiny(**quick, **{"collector.total_frames": 80}), run)
    assert episodes is not None  # the test ran again, at step 80
    assert read_csv(run / "logs/scalars/test/success_rate.csv")[-1][0] == 80
    assert [step for step, _ in read_csv(run / "logs/scalars/test/success_rate.csv")] == [40, 80]
    assert episodes["episode_return"].numel() == 4  # eval.test_episodes scenes, one episode each
    assert len(list((tmp_path / "plans").glob("*.pt"))) == 1  # the planner's r: planned once, then cached
    # and a finished run resumed at the same budget is not tested twice
    assert train(compose_tiny(**quick, **{"collector.total_frames": 80}), run) is None
    assert [step for step, _ in read_csv(run / "logs/scalars/test/success_rate.csv")] == [40, 80]


def test_paths_with_hydra_grammar_are_quoted_and_everything_else_passes():
    from trainers.train import quote_paths

    args = [
        "resume=runs/s/mp=vmp,seed=0",
        "seed=1",
        "hydra.run.dir=out/a=b",
        "resume='already'",
        "resume=plain/dir",
    ]
    assert quote_paths(args) == [
        "resume='runs/s/mp=vmp,seed=0'",
        "seed=1",
        "hydra.run.dir='out/a=b'",
        "resume='already'",
        "resume=plain/dir",
    ]
    assert quote_paths(["resume=it's=here"]) == ["resume='it\\'s=here'"]


def test_cli_resumes_a_sweep_run_directory_typed_as_is(tmp_path):
    # a sweep names its runs after their overrides: = and , are hydra grammar
    run = tmp_path / "mp=vmp,phase=relu,seed=0"
    quick = {"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"}
    train(compose_tiny(**quick), run)
    result = cli(f"resume={run}", "collector.total_frames=20")
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"{run} had already finished at step 20" in result.stdout


def test_a_run_killed_before_its_first_checkpoint_logs_every_step_once_when_continued(tmp_path):
    """Killed before its first checkpoint, a run left CSV rows but nothing to resume from: it starts again at
    step 0 (resume= of a sweep picks such runs up) and must not append its rows to the old ones."""
    run = tmp_path / "run"
    quick = {"collector.total_frames": 40, "eval.interval": 0, "eval.test_at_end": "false"}
    train(compose_tiny(**quick), run)
    (run / ckpt.CHECKPOINT).unlink()  # as if killed after logging steps 20 and 40, before saving
    train(compose_tiny(**quick), run)
    assert [s for s, _ in read_csv(run / "logs" / "scalars" / "train" / "episodes.csv")] == [20, 40]


def test_a_resume_below_the_checkpointed_step_is_refused_and_changes_nothing(tmp_path):
    """Resuming a run checkpointed at step 20 with a budget of 10 would rewrite its config.yaml with a budget
    it never had and train nothing: refused, naming the field and the checkpoint's step."""
    from trainers.train import _resume_config

    run = tmp_path / "run"
    train(
        compose_tiny(**{"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"}), run
    )
    before = {path: path.read_bytes() for path in run.rglob("*") if path.is_file()}
    with pytest.raises(ValueError, match=r"collector\.total_frames \(10\) must be >= 20: .* env step 20"):
        _resume_config(None, run, ["collector.total_frames=10"])
    assert {path: path.read_bytes() for path in run.rglob("*") if path.is_file()} == before
    assert _resume_config(None, run, ["collector.total_frames=20"]).collector.total_frames == 20


def test_a_fresh_launch_into_a_run_directory_is_refused_and_changes_nothing(tmp_path):
    """Re-running a command into a directory that holds a checkpoint (a fixed hydra.run.dir, here with a
    changed learning rate) must not continue that run under the new config: it is refused, naming the
    directory, resume= and the differing key, and no file in the directory changes."""
    run = tmp_path / "run"
    quick = overrides(**{"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"})
    assert cli(*quick, f"hydra.run.dir={run}").returncode == 0
    before = {path: path.read_bytes() for path in run.rglob("*") if path.is_file()}
    refused = cli(*quick, "optim.lr=1e-3", f"hydra.run.dir={run}")
    assert refused.returncode != 0
    assert f"{run} already holds a training run" in refused.stderr
    assert "optim.lr (0.0003 -> 0.001)" in refused.stderr and f"resume={run}" in refused.stderr
    after = {path: path.read_bytes() for path in run.rglob("*") if path.is_file()}
    assert after == before
    # the same command without a change is refused too: only resume= continues a run
    assert cli(*quick, f"hydra.run.dir={run}").returncode != 0
    assert cli(f"resume={run}", "collector.total_frames=40").returncode == 0


def test_the_semi_mdp_discount_and_layer_norm_critics_are_wired_as_configured():
    """loss.discount=time discounts by gamma^dt through TorchRL's steps_to_next_obs key; the default keeps a
    constant gamma per macro step. network.critic_layer_norm puts LayerNorm in the Q networks only."""
    from torch import nn

    from trainers.factory import make_env, make_loss, make_sac_agent

    for discount, expected in (("step", "steps_to_next_obs"), ("time", ("next", "dt"))):
        cfg = compose_tiny(**{"loss.discount": discount, "network.critic_layer_norm": "true"})
        env = make_env(cfg, num_envs=2, seed=0)
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        loss, _ = make_loss(cfg, actor, critic)
        assert loss.value_estimator.tensor_keys.steps_to_next_obs == expected
        assert any(isinstance(m, nn.LayerNorm) for m in critic.modules())
        assert not any(isinstance(m, nn.LayerNorm) for m in actor.modules())
        # the discount is applied: a batch with dt = 0.5 gives a target between gamma and gamma^0 bounds
        batch = env.rand_step(env.reset())
        batch["next", "dt"] = torch.full_like(batch["next", "dt"], 0.5)
        with torch.no_grad():
            values = loss.value_estimator.value_estimate(batch.set(("next", "state_value"), torch.ones(2, 1)))
        gamma = cfg.loss.gamma ** (0.5 if discount == "time" else 1.0)
        not_done = (~batch["next", "terminated"]).float()
        torch.testing.assert_close(values, batch["next", "reward"] + gamma * not_done, atol=1e-6, rtol=0)


@pytest.mark.parametrize("layer_norm", [False, True], ids=["table_a1", "layer_norm"])
def test_fused_critics_give_sacloss_the_same_losses_and_gradients(layer_norm):
    """loss.fused_critics evaluates all Q networks in one batched forward from SACLoss's stacked parameters;
    losses and every parameter's gradient must be those of SACLoss's own loop over the critics."""
    from trainers.factory import make_env, make_loss, make_sac_agent

    grads, values = {}, {}
    for fused in (False, True):
        cfg = compose_tiny(
            **{"loss.fused_critics": str(fused).lower(), "network.critic_layer_norm": str(layer_norm).lower()}
        )
        env = make_env(cfg, num_envs=16, seed=0)
        torch.manual_seed(0)
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        loss, _ = make_loss(cfg, actor, critic)
        loss.set_vmap_randomness("different")  # SACLoss rebuilds its critic function: fused ones stay fused
        assert (type(loss._vmap_qnetworkN0).__name__ == "_FusedCritics") == fused
        torch.manual_seed(1)
        batch = env.rollout(4, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
        torch.manual_seed(2)  # the same actions drawn inside the loss
        out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        values[fused] = torch.stack(
            [out[key].detach() for key in ("loss_actor", "loss_qvalue", "loss_alpha")]
        )
        grads[fused] = {name: p.grad.clone() for name, p in loss.named_parameters() if p.grad is not None}
    torch.testing.assert_close(values[True], values[False], rtol=1e-5, atol=1e-6)
    assert grads[True].keys() == grads[False].keys() and any("qvalue" in name for name in grads[True])
    for name, grad in grads[True].items():
        torch.testing.assert_close(grad, grads[False][name], rtol=1e-4, atol=1e-6, msg=name)


@pytest.mark.parametrize("fused", [False, True], ids=["sacloss_critics", "fused_critics"])
def test_bfloat16_products_keep_float32_parameters_and_the_float32_step_within_bfloat16_rounding(fused):
    """network.matmul_dtype=bfloat16 runs the networks' products in a gradient step in bfloat16 (autocast):
    the parameters and their names stay those of float32 (checkpoints move between the two), the losses and
    gradients stay within bfloat16's rounding (8 bits of mantissa) of the float32 step, and acting (any batch
    outside a gradient step, and a gradient step's batches below 64 rows) is float32 exactly."""
    from trainers.factory import MatmulDtypeMLP, gradient_step, make_env, make_loss, make_sac_agent

    values, grads, params, actors = {}, {}, {}, {}
    for dtype in ("float32", "bfloat16"):
        cfg = compose_tiny(**{"loss.fused_critics": str(fused).lower(), "network.matmul_dtype": dtype})
        env = make_env(cfg, num_envs=16, seed=0)
        torch.manual_seed(0)
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        assert isinstance(critic.module, MatmulDtypeMLP) == (dtype == "bfloat16")
        loss, _ = make_loss(cfg, actor, critic)
        params[dtype] = {name: p.dtype for name, p in loss.state_dict().items()}
        torch.manual_seed(1)
        batch = env.rollout(4, break_when_any_done=False).reshape(-1).exclude("loc", "scale")  # 64 rows
        torch.manual_seed(2)
        with gradient_step():
            out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        values[dtype] = torch.stack([out[key].detach() for key in ("loss_actor", "loss_qvalue")])
        grads[dtype] = torch.cat([p.grad.flatten() for p in loss.parameters() if p.grad is not None])
        actors[dtype] = actor.module[0].module[0]  # the MLP: observation -> (loc, pre-softplus scale)
    assert params["bfloat16"] == params["float32"] and set(params["float32"].values()) == {torch.float32}
    assert not torch.equal(values["bfloat16"], values["float32"])  # the products did run in bfloat16
    torch.testing.assert_close(values["bfloat16"], values["float32"], rtol=3e-2, atol=1e-3)
    cosine = torch.nn.functional.cosine_similarity(grads["bfloat16"], grads["float32"], dim=0)
    assert cosine > 0.999, cosine
    one, many = torch.randn(1, actors["float32"].in_features), torch.randn(64, actors["float32"].in_features)
    assert torch.equal(actors["bfloat16"](many), actors["float32"](many))  # acting: float32
    with gradient_step():
        assert torch.equal(actors["bfloat16"](one), actors["float32"](one))  # below the 64-row floor
        inside = actors["bfloat16"](many)
    assert inside.dtype == torch.float32 and not torch.equal(inside, actors["float32"](many))


def test_bfloat16_products_leave_the_input_and_output_layers_in_float32(monkeypatch):
    """Observations and actions go in, Q-values and the policy's location and scale come out, through float32
    products: bfloat16 would round them to 8 significant bits. The hidden products run in bfloat16, in the
    MLP's own forward and in the fused critics."""
    from trainers.factory import FusedLayers, MatmulDtypeMLP, gradient_step

    mlp = MatmulDtypeMLP(in_features=6, out_features=3, num_cells=[32, 32, 32], matmul_dtype=torch.bfloat16)
    fused = FusedLayers(mlp, (), what="test", hint="")
    params = TensorDict.from_module(mlp).expand(2).clone()  # two stacked copies, as the critics
    seen = []
    linear, baddbmm = torch.nn.functional.linear, torch.baddbmm

    def recording_linear(x, weight, bias=None):
        seen.append((x.dtype, weight.dtype))
        return linear(x, weight, bias)

    def recording_baddbmm(bias, x, weight):
        seen.append((x.dtype, weight.dtype))
        return baddbmm(bias, x, weight)

    monkeypatch.setattr(torch.nn.functional, "linear", recording_linear)
    monkeypatch.setattr(torch, "baddbmm", recording_baddbmm)
    x = torch.randn(128, 6)
    bf16, f32 = (torch.bfloat16, torch.bfloat16), (torch.float32, torch.float32)
    with gradient_step():
        out = mlp(x)
        assert seen == [f32, bf16, bf16, f32] and out.dtype == torch.float32
        seen.clear()
        stacked = fused(x[None], params, torch.bfloat16)
        assert seen == [f32, bf16, bf16, f32] and stacked.dtype == torch.float32
    torch.testing.assert_close(stacked[0], out, rtol=1e-2, atol=1e-2)  # two bfloat16 kernels: to its rounding


@pytest.mark.parametrize("native", [False, True])
def test_bfloat16_products_asked_for_on_an_emulating_device_warn_naming_the_field(monkeypatch, native):
    import warnings

    from trainers import factory

    monkeypatch.setattr(factory, "native_bfloat16", lambda device: native)
    cfg = compose_tiny(**{"network.matmul_dtype": "bfloat16"})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert factory.matmul_dtype(cfg, torch.device("cpu")) == torch.bfloat16  # asked for: kept
    messages = [str(w.message) for w in caught if "matmul_dtype" in str(w.message)]
    if native:
        assert messages == []
    else:
        assert len(messages) == 1 and "network.matmul_dtype=bfloat16 on cpu" in messages[0]
        assert "network.matmul_dtype=auto" in messages[0]
    # one hidden layer has no hidden product: nothing would run in bfloat16, so nothing to warn about
    one_layer = compose_tiny(**{"network.matmul_dtype": "bfloat16", "network.hidden_sizes": [32]})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        factory.matmul_dtype(one_layer, torch.device("cpu"))
    assert not [w for w in caught if "matmul_dtype" in str(w.message)]


@pytest.mark.parametrize("native", [False, True])
def test_auto_matmul_dtype_is_bfloat16_only_where_the_device_multiplies_it_natively(monkeypatch, native):
    from torchrl.modules import MLP

    from trainers import factory

    probe = factory.native_bfloat16
    assert isinstance(probe("cpu"), bool) and probe("meta") is False  # answers here, and no for the unknown
    monkeypatch.setattr(factory, "native_bfloat16", lambda device: native)
    cfg = compose_tiny(**{"network.matmul_dtype": "auto"})
    assert factory.matmul_dtype(cfg, torch.device("cpu")) == (torch.bfloat16 if native else torch.float32)
    actor, critic = factory.make_sac_agent(
        cfg, factory.make_env(cfg, num_envs=2, seed=0), torch.device("cpu")
    )
    assert type(critic.module) is (factory.MatmulDtypeMLP if native else MLP)
    assert type(actor.module[0].module[0]) is type(critic.module)


def test_foreach_soft_update_moves_the_targets_as_torchrl_soft_update_does():
    """make_loss's target updater (one foreach lerp per parameter group) against TorchRL's SoftUpdate, from the
    same online and target parameters: the targets after three steps agree to float32 rounding, and moved."""
    from torchrl.objectives import SoftUpdate

    from trainers.factory import ForeachSoftUpdate, make_env, make_loss, make_sac_agent

    cfg = compose_tiny()
    env = make_env(cfg, num_envs=2, seed=0)
    targets = {}
    for updater_class in (SoftUpdate, ForeachSoftUpdate):
        torch.manual_seed(0)
        loss, updater = make_loss(cfg, *make_sac_agent(cfg, env, torch.device("cpu")))
        assert type(updater) is ForeachSoftUpdate
        updater = updater_class(loss, tau=cfg.loss.tau)
        start = loss.target_qvalue_network_params.clone()
        with torch.no_grad():
            for k, p in enumerate(loss.qvalue_network_params.flatten_keys().values()):
                p.add_(torch.full_like(p, 1.0 + k))
        for _ in range(3):
            updater.step()
        targets[updater_class] = loss.target_qvalue_network_params.clone()
    for key, ours in targets[ForeachSoftUpdate].flatten_keys().items():
        torch.testing.assert_close(ours, targets[SoftUpdate].flatten_keys()[key], rtol=1e-6, atol=1e-7)
        assert not torch.allclose(ours, start.flatten_keys()[key])


def test_fused_critics_refuse_a_critic_layer_they_cannot_read():
    from torchrl.modules import ValueOperator
    from torchrl.objectives import SACLoss

    from trainers.factory import _FusedCritics, fuse_critics, make_env, make_sac_agent

    for odd, name in ((torch.nn.BatchNorm1d(4), "BatchNorm1d"), (torch.nn.Softmax(dim=0), "Softmax")):
        critic = ValueOperator(torch.nn.Sequential(torch.nn.Linear(3, 4), odd), in_keys=["x"])
        with pytest.raises(
            TypeError, match=rf"cannot fuse critic layer 1: {name}.*loss\.fused_critics=false"
        ):
            _FusedCritics(critic)
    cfg = compose_tiny()
    actor, critic = make_sac_agent(cfg, make_env(cfg, num_envs=2, seed=0), torch.device("cpu"))
    with pytest.raises(TypeError, match=r"the SACLoss that trainers\.factory\.make_loss builds"):
        fuse_critics(SACLoss(actor, critic))


@pytest.mark.parametrize("fused", ["false", "true"], ids=["sacloss_critics", "fused_critics"])
def test_a_compiled_gradient_step_compiles_once_and_takes_the_eager_step(monkeypatch, fused):
    """compile.enabled=true must run compiled: with SACLoss's pseudo-vmap (loss.deactivate_vmap) dynamo
    recompiled on every call and silently fell back to eager; with the fused critics (the default) it must
    compile once too. Dynamo's eager backend keeps this test fast; the guards and recompilations it checks are
    the same under inductor."""
    import functools

    from trainers.factory import make_env, make_loss, make_optimizer, make_sac_agent, make_update

    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", functools.partial(real_compile, backend="eager"))
    torch._dynamo.reset()
    results = {}
    for enabled in ("false", "true"):
        cfg = compose_tiny(
            **{"compile.enabled": enabled, "network.hidden_sizes": "[8,8]", "loss.fused_critics": fused}
        )
        env = make_env(cfg, num_envs=16, seed=0)
        torch.manual_seed(0)
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target = make_loss(cfg, actor, critic)
        update = make_update(cfg, loss, make_optimizer(cfg, loss), target)
        batch = env.rollout(4, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
        torch.manual_seed(1)
        # one graph for the objective plus a recompilation after the first step are expected; one per call
        # (the bug) exceeds a limit of 6 by the eighth call and raises
        with torch._dynamo.config.patch(recompile_limit=6, fail_on_recompile_limit_hit=True):
            results[enabled] = torch.stack([update(batch) for _ in range(8)])
    torch._dynamo.reset()
    # the same eight steps: same losses, up to float rounding (compiled vmap or fused against eager)
    torch.testing.assert_close(results["true"], results["false"], rtol=1e-4, atol=1e-5)


@pytest.mark.skipif(
    not compiler_available(torch.device("cpu")),
    reason="inductor needs a C++ compiler (compile.enabled=auto stays eager without one)",
)
def test_an_inductor_compiled_step_takes_the_eager_step(monkeypatch):
    """compile.enabled=auto compiles the thesis's long runs with inductor and compile.recompute: their steps must
    be the eager ones (the other compile tests use dynamo's eager backend, which generates no code). With the
    policy noise set to zero both paths are deterministic: 10 steps on fixed batches, float32, 1e-5."""
    import torch.distributions.normal

    from trainers.factory import make_env, make_loss, make_optimizer, make_sac_agent, make_update

    monkeypatch.setattr(
        torch.distributions.normal,
        "_standard_normal",
        lambda shape, dtype, device: torch.zeros(shape, dtype=dtype, device=device),
    )
    torch._dynamo.reset()
    steps = {}
    for enabled in ("false", "true"):
        cfg = compose_tiny(**{"compile.enabled": enabled, "network.hidden_sizes": "[16,16]"})
        env = make_env(cfg, num_envs=16, seed=0)
        torch.manual_seed(0)
        actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
        loss, target = make_loss(cfg, actor, critic)
        update = make_update(cfg, loss, make_optimizer(cfg, loss), target)
        torch.manual_seed(1)
        batch = env.rollout(4, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
        losses = torch.stack([update(batch) for _ in range(10)])
        steps[enabled] = (losses, torch.cat([p.detach().flatten() for p in loss.parameters()]))
    torch._dynamo.reset()
    for compiled, eager in zip(steps["true"], steps["false"]):
        torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)


def test_compile_recompute_saves_no_boolean_masks_for_the_backward(monkeypatch):
    """compile.recompute: the compiled step's backward recomputes ReLU's masks instead of saving them as
    booleans (inductor writes booleans slowly on some CPUs, benchmarks/profile_compile.py). The saved tensors
    are seen through saved_tensors_hooks under AOTAutograd's min-cut partitioner (inductor's), with eager
    kernels to stay fast. With compile.recompute=false this very step saves 4 boolean masks (checked when
    the option was added; a compilation each way costs ~25 s, so only this side runs here)."""
    import functools

    from trainers.factory import make_env, make_loss, make_optimizer, make_sac_agent, make_update

    monkeypatch.setattr(
        torch, "compile", functools.partial(torch.compile, backend="aot_eager_decomp_partition")
    )
    torch._dynamo.reset()
    cfg = compose_tiny(
        **{"compile.enabled": "true", "network.hidden_sizes": "[8,8]", "compile.recompute": "true"}
    )
    env = make_env(cfg, num_envs=16, seed=0)
    actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
    loss, target = make_loss(cfg, actor, critic)
    update = make_update(cfg, loss, make_optimizer(cfg, loss), target)
    batch = env.rollout(4, break_when_any_done=False).reshape(-1).exclude("loc", "scale")
    for _ in range(2):  # compiled, and recompiled once after the first step
        update(batch)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.dtype) or t, lambda t: t):
        update(batch)
    torch._dynamo.reset()
    assert saved, "nothing saved for the backward: the hooks saw no compiled step"
    assert torch.bool not in saved, sorted(set(map(str, saved)))


def test_resume_of_a_sweep_directory_continues_every_unfinished_run(tmp_path):
    sweep = tmp_path / "sweep"
    quick = {"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"}
    for seed in (0, 1):
        train(compose_tiny(**quick, seed=seed), sweep / f"seed={seed}")
    result = cli(f"resume={sweep}", "collector.total_frames=40")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "continuing its 2 unfinished run(s)" in result.stdout
    for seed in (0, 1):
        assert ckpt.load_checkpoint(sweep / f"seed={seed}" / ckpt.CHECKPOINT)["frames"] == 40
    again = cli(f"resume={sweep}", "collector.total_frames=40")
    assert again.returncode == 0 and "continuing its 0 unfinished run(s)" in again.stdout


# -- the evaluation video ------------------------------------------------------------------------------------
def test_logger_video_logs_one_evaluation_episode_per_evaluation_under_logs_videos(tmp_path):
    from envs.render import run_episode
    from trainers.evaluate import load_policy
    from trainers.train import VIDEO_FRAMES_PER_STEP

    run = tmp_path / "run"
    quick = {"collector.total_frames": 40, "eval.interval": 20, "eval.test_at_end": "false"}
    train(compose_tiny(**quick, **{"logger.video": "true"}), run)
    videos = run / "logs" / "videos" / "eval"
    # one per evaluation
    assert sorted(path.name for path in videos.iterdir()) == ["episode_20.pt", "episode_40.pt"]
    video = torch.load(videos / "episode_40.pt", weights_only=True)
    assert video.dtype == torch.uint8 and video.shape[0] == 1 and video.shape[2:] == (3, 312, 540)
    # the episode of the final (checkpointed) actor on the scene of eval.seed, 1 + 4 frames per macro step
    cfg, env, actor = load_policy(run)
    episode = run_episode(env, actor, seed=cfg.eval.seed, max_steps=cfg.eval.max_episode_steps)
    assert video.shape[1] == 1 + VIDEO_FRAMES_PER_STEP * episode.n_steps > 1
    # recording draws from no random generator of the training: the same run without it logs the same curves
    train(compose_tiny(**quick), tmp_path / "plain")
    assert not any((tmp_path / "plain" / "logs" / "videos").iterdir())
    for name in ("train/loss_actor", "train/loss_qvalue", "eval/episode_return"):
        path = Path("logs/scalars") / f"{name}.csv"
        assert read_csv(run / path) == read_csv(tmp_path / "plain" / path), name
    # without a logger there is nothing to log to
    train(compose_tiny(**quick, logger="none", **{"logger.video": "true"}), tmp_path / "none")
    assert not (tmp_path / "none" / "logs").exists()


# -- resuming, as an audit of the command line found it (session 16) ----------------------------------------
@pytest.mark.parametrize(
    "change",
    [
        "seed=7",
        "dataset.name=sine",
        "mp.name=promp",
        "phase.name=linear",
        "network.critic_layer_norm=true",
        "env.num_envs=4",
    ],
)
def test_a_resumed_run_keeps_its_cell_and_networks(tmp_path, change):
    """``resume=`` with another dataset, MP, phase, seed, environment or networks used to train on and rewrite
    the saved config, filing a run under a cell it never was. How it goes on learning may change (a lower
    entropy target for a continuation, as docs/make_misses.sh does), and so may budgets, evaluation,
    bookkeeping, devices and collection; restating a saved value is no change."""
    from trainers.train import _resume_config

    run = tmp_path / "run"
    train(
        compose_tiny(**{"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"}), run
    )
    with pytest.raises(
        ValueError, match=rf"{re.escape(change.split('=')[0])}: a resumed run keeps what it is"
    ):
        _resume_config(None, run, [change])
    free = [
        "seed=0",
        "mp.name=vmp",
        "collector.total_frames=40",
        "eval.interval=20",
        "loss.target_entropy=-16",
    ]
    free += ["optim.lr=0.001", "collector.batch_runs=false", "env.device=cpu"]
    same = _resume_config(None, run, free)
    assert same.collector.total_frames == 40 and same.loss.target_entropy == -16


def test_a_sweep_killed_before_its_later_cells_started_continues_them_all(tmp_path, tiny_preset):
    """Every cell's config is on disk before the first trains (the default launcher), so ``resume=<sweep>``
    finds the cells that never started (hydra's basic launcher made a cell's directory only when it started,
    and such cells were skipped)."""
    sweep = tmp_path / "sweep"
    first, second = sweep / "mp=promp,preset=tiny", sweep / "mp=vmp,preset=tiny"
    command = [sys.executable, "-m", "trainers.train", "-m", "mp=promp,vmp", "preset=tiny", tiny_preset]
    killed = subprocess.Popen(
        [*command, f"hydra.sweep.dir={sweep}"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and killed.poll() is None and not (first / ckpt.CHECKPOINT).exists():
        time.sleep(0.02)
    assert killed.poll() is None, f"the sweep ended before it could be killed: {killed.stderr.read()[-2000:]}"
    os.kill(killed.pid, signal.SIGKILL)
    killed.wait()
    assert (second / "config.yaml").exists() and not (second / ckpt.CHECKPOINT).exists()
    resumed = cli(f"resume={sweep}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "continuing its 2 unfinished run(s)" in resumed.stdout
    for run in (first, second):
        state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
        assert state["frames"] == 60 and state["tested"]
        assert [step for step, _ in read_csv(run / "logs" / "scalars" / "test" / "episode_return.csv")] == [
            60
        ]


@pytest.mark.parametrize("together", [False, True], ids=["one by one", "one process"])
def test_a_failed_final_test_loses_no_training_and_runs_again_when_resumed(tmp_path, tiny_preset, together):
    """The final test runs after every run's last checkpoint: a test that fails (here: its plan cache cannot
    be made) leaves each run trained to its budget, untested, and an unfinished run that, resumed, is tested
    once. One by one (the default launcher, which trains the other cells after one failed, as hydra's basic
    launcher does) and in one process (the batched launcher, where it used to cost the other runs their last
    stretch and, resumed together, crashed on a closed collector)."""
    sweep, blocker = tmp_path / "sweep", tmp_path / "a_file"
    blocker.write_text("not a directory")
    launcher = ["hydra/launcher=batched"] if together else []
    cells = "seed=0,1" if together else "mp=promp,vmp"
    result = cli(
        "-m", cells, "preset=tiny", tiny_preset, *launcher, f"hydra.sweep.dir={sweep}",
        f"plan_cache_dir={blocker / 'plans'}",
    )  # fmt: skip
    assert result.returncode != 0
    runs = sorted(path.parent for path in sweep.glob("*/config.yaml"))
    assert len(runs) == 2
    for run in runs:
        state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
        assert state["frames"] == 60 and not state["tested"]  # trained to the end, untested
    resumed = cli(f"resume={sweep}", *launcher, f"plan_cache_dir={tmp_path / 'plans'}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for run in runs:
        state = ckpt.load_checkpoint(run / ckpt.CHECKPOINT)
        assert state["frames"] == 60 and state["tested"]
        assert [step for step, _ in read_csv(run / "logs" / "scalars" / "test" / "episode_return.csv")] == [
            60
        ]


def test_resume_of_a_directory_that_is_no_run_leaves_nothing_behind(tmp_path):
    missing = tmp_path / "typo"
    result = cli(f"resume={missing}")
    assert result.returncode != 0 and "no such directory; nothing was started" in result.stderr
    assert not missing.exists()  # hydra's run directory (it is ${resume}) was never made
    result = cli("resume=None")  # a string to hydra (only an unquoted null, in any case, is None): a path
    assert result.returncode != 0 and "resume=None: no such directory" in result.stderr
    assert not (ROOT / "None").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    result = cli(f"resume={empty}")
    assert result.returncode != 0 and "neither a run directory" in result.stderr


def test_a_refused_fresh_launch_leaves_no_directory(tmp_path):
    """hydra makes the run directory, its record and its log before the trainer's checks run: a refused launch
    (here a number where a list belongs) used to leave them, one directory per typo under runs/."""
    run = tmp_path / "runs" / "run"
    result = cli(*overrides(), "network.hidden_sizes=16", f"hydra.run.dir={run}")
    assert result.returncode != 0 and "network.hidden_sizes (16) must be a non-empty list" in result.stderr
    assert not run.exists()


def test_an_added_key_that_nothing_reads_is_refused_naming_it(tmp_path):
    """``+optim.weight_decay=0.1`` composed, was saved in config.yaml and read by nothing: a sweep over it made
    runs that differ in name only."""
    result = cli(*overrides(), "+optim.weight_decay=0.1", f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode != 0
    assert "optim.weight_decay: not a key of configs/train.yaml" in result.stderr
    assert not (tmp_path / "run" / ckpt.CHECKPOINT).exists()


def test_train_leaves_no_log_file_open(tmp_path):
    """TorchRL's CSV logger closes its files only when garbage-collected, and a run is in a reference cycle:
    a notebook kept ~20 descriptors open per train() call until the cyclic collector ran."""
    import gc

    def open_csv() -> int:
        fds = Path("/proc/self/fd")
        return sum(1 for fd in fds.iterdir() if os.path.realpath(fd).endswith(".csv")) if fds.exists() else 0

    gc.collect()
    before = open_csv()
    gc.disable()  # the files must be closed by train() itself, not by a collection
    try:
        train(
            compose_tiny(**{"collector.total_frames": 20, "eval.interval": 0, "eval.test_at_end": "false"}),
            tmp_path,
        )
        assert open_csv() == before
    finally:
        gc.enable()


def test_an_interrupted_train_leaves_no_log_file_open_and_resumes(tmp_path, monkeypatch):
    """A KeyboardInterrupt mid-run (Ctrl-C in a notebook) released the run's files only at garbage collection;
    the same process then resumes from the last checkpoint."""
    import gc

    import trainers.train as trainer

    def open_csv() -> int:
        return sum(1 for fd in Path("/proc/self/fd").iterdir() if os.path.realpath(fd).endswith(".csv"))

    quick = {
        "collector.total_frames": 40,
        "checkpoint.interval": 20,
        "eval.interval": 0,
        "eval.test_at_end": "false",
    }
    cfg = compose_tiny(**quick)
    after_updates = trainer._Run.after_updates

    def interrupt_late(self, *args):
        after_updates(self, *args)
        if self.frames >= 30:
            raise KeyboardInterrupt

    gc.collect()
    before = open_csv()
    gc.disable()
    try:
        monkeypatch.setattr(trainer._Run, "after_updates", interrupt_late)
        with pytest.raises(KeyboardInterrupt):
            train(cfg, tmp_path)
        assert open_csv() == before
    finally:
        gc.enable()
    monkeypatch.undo()
    assert ckpt.load_checkpoint(tmp_path / ckpt.CHECKPOINT)["frames"] == 20
    train(cfg, tmp_path)
    assert ckpt.load_checkpoint(tmp_path / ckpt.CHECKPOINT)["frames"] == 40
