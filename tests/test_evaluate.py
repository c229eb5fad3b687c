"""The test protocol (thesis 4.1) and its tables: per run from the CLI, and the thesis-style sweep aggregate."""

import csv
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY_PLANNER
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from trainers import checkpoint as ckpt
from trainers.config import CONFIG_DIR, RUN_CONFIG
from trainers.evaluate import (
    EXTRA_ROWS,
    GAP_ROWS,
    SUMMARY_CSV,
    SUMMARY_MD,
    TEST_CSV,
    TEST_MD,
    TEST_ROWS,
    aggregate_sweep,
    evaluate_run,
    main,
)
from trainers.train import train

ROOT = Path(__file__).resolve().parent.parent
#: the rows of Tables 4.1-4.4, in the thesis's order
THESIS_ROWS = ["r", "r_sim", "r_speed", "r_goal", "r_col", "success rate", "number of via points"]
#: the rows after the thesis's: via points and paths against the demonstrations, cut-off episodes, the planner
NEW_ROWS = [
    "via points inside",
    "path inside band",
    "path Mahalanobis",
    "unfinished",
    "planner r",
    "gap to planner",
    "within 0.1 of planner",
]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """A run trained for a few steps (in-process), with its checkpoint and config."""
    tiny = {
        "dataset": "lshape",
        "env.num_envs": 2,
        "network.hidden_sizes": "[16,16]",
        "optim.batch_size": 16,
        "collector.total_frames": 40,
        "collector.init_random_frames": 20,
        "replay_buffer.size": 1000,
        "logger.interval": 20,
        "logger.progress_bar": "false",
        "checkpoint.interval": 20,
        "eval.interval": 0,
        "eval.test_at_end": "false",
        "eval.test_episodes": 4,
        **TINY_PLANNER,
        "plan_cache_dir": tmp_path_factory.mktemp("plans"),
    }
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("train", overrides=[f"{key}={value}" for key, value in tiny.items()])
    run = tmp_path_factory.mktemp("run")
    train(cfg, run)
    return run


def read_table(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="") as file:
        return {row["metric"]: row for row in csv.DictReader(file)}


def test_the_table_rows_are_the_thesis_rows():
    assert list(TEST_ROWS) == THESIS_ROWS
    assert [*EXTRA_ROWS, *GAP_ROWS] == NEW_ROWS


def test_evaluate_cli_writes_the_test_table_deterministically(trained_run):
    # episodes= replaces the run's eval.test_episodes (4): 6 scenes of eval.test_seed, one episode each
    command = [sys.executable, "-m", "trainers.evaluate", f"run={trained_run}", "episodes=6"]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    table = read_table(trained_run / TEST_CSV)
    assert list(table) == [*THESIS_ROWS, *NEW_ROWS]
    assert {row["episodes"] for row in table.values()} == {"6"}
    mean = {label: float(row["mean"]) for label, row in table.items()}
    for share in (
        "via points inside",
        "path inside band",
        "unfinished",
        "success rate",
        "within 0.1 of planner",
    ):
        assert 0.0 <= mean[share] <= 1.0, share
    assert mean["path Mahalanobis"] >= 0.0
    assert mean["number of via points"] >= 1.0
    assert mean["r_col"] <= 0.0
    # the gap is per scene, so its mean is the difference of the means
    assert mean["gap to planner"] == pytest.approx(mean["r"] - mean["planner r"], abs=1e-9)
    markdown = (trained_run / TEST_MD).read_text()
    assert all(f"| {row} |" in markdown for row in [*THESIS_ROWS, *NEW_ROWS])
    cfg = OmegaConf.load(trained_run / RUN_CONFIG)
    assert f"6 deterministic episodes on the scenes of seed {cfg.eval.test_seed}" in markdown
    assert markdown in result.stdout
    # fixed scenes: the same policy gives the same table, the planner's rows from its cache
    plans = sorted(Path(cfg.plan_cache_dir).glob("*.pt"))
    assert len(plans) == 1
    first = (trained_run / TEST_CSV).read_text()
    main([f"run={trained_run}", "episodes=6"])
    assert (trained_run / TEST_CSV).read_text() == first
    assert sorted(Path(cfg.plan_cache_dir).glob("*.pt")) == plans
    # planner=false leaves the planner's rows out and the others as they were
    main([f"run={trained_run}", "episodes=6", "planner=false"])
    without = read_table(trained_run / TEST_CSV)
    assert list(without) == [*THESIS_ROWS, *EXTRA_ROWS]
    assert all(without[label] == table[label] for label in without)


def test_a_run_saved_before_the_scene_protocol_is_tested_with_todays_defaults(trained_run, tmp_path):
    """A config with ``eval.test_steps``/``eval.test_envs`` and no ``planner``: the test still runs."""
    run = tmp_path / "old"
    run.mkdir()
    shutil.copy(trained_run / "checkpoint.pt", run)
    cfg = OmegaConf.load(trained_run / RUN_CONFIG)
    for key in ("test_episodes", "test_seed"):
        cfg.eval.pop(key)
    cfg.eval.test_steps, cfg.eval.test_envs = 1000, 10
    for key in ("planner", "planner_data", "plan_cache_dir"):
        cfg.pop(key)
    OmegaConf.save(cfg, run / RUN_CONFIG)
    main([f"run={run}", "episodes=3", "planner=false"])
    table = read_table(run / TEST_CSV)
    assert list(table) == [*THESIS_ROWS, *EXTRA_ROWS]
    assert {row["episodes"] for row in table.values()} == {"3"}
    defaults = OmegaConf.load(Path(CONFIG_DIR) / "train.yaml")
    assert f"on the scenes of seed {defaults.eval.test_seed}" in (run / TEST_MD).read_text()


def test_sweep_aggregate_is_laid_out_like_the_thesis_tables(trained_run, tmp_path):
    """Four cells x two seeds with known test tables: columns in thesis order, mean +/- std over seeds."""
    sweep = tmp_path / "sweep"
    cfg = OmegaConf.load(trained_run / RUN_CONFIG)
    for mp in ("vmp", "promp"):
        for phase in ("relu", "linear"):
            for seed in (0, 1):
                run = sweep / f"mp={mp},phase={phase},seed={seed}"
                run.mkdir(parents=True)
                # ProMP: a checkpoint as if stopped at 24 env steps after 90 s; VMP: one without a wall clock
                state = ckpt.load_checkpoint(trained_run / ckpt.CHECKPOINT)
                state.pop("format_version")
                if mp == "promp":
                    state.update(frames=24, wall_clock_s=90.0)
                else:
                    state.pop("wall_clock_s")
                ckpt.save_checkpoint(state, run / ckpt.CHECKPOINT)
                cfg.mp.name, cfg.phase.name, cfg.seed = mp, phase, seed
                OmegaConf.save(cfg, run / RUN_CONFIG)
                # r = 1 + 2 * seed (+ 10 for VMP): mean over seeds 2 (12), std 1
                value = 1 + 2 * seed + (10 if mp == "vmp" else 0)
                # VMP ReLU's tables have today's rows; the others' predate the rows after the thesis's
                labels = [*THESIS_ROWS, *NEW_ROWS] if (mp, phase) == ("vmp", "relu") else THESIS_ROWS
                rows = "".join(f"{label},{value},0.5,7\n" for label in labels)
                (run / TEST_CSV).write_text("metric,mean,std,episodes\n" + rows)
                if mp == "vmp" and phase == "relu":  # the trainer's cumulative wall clock, last row counts
                    log = run / "logs" / "scalars" / "train"
                    log.mkdir(parents=True)
                    (log / "wall_clock_s.csv").write_text(f"20,5.0\n40,{60 * (2 + seed)}\n")
    text = aggregate_sweep(sweep)
    assert (sweep / SUMMARY_MD).read_text() == text
    header, _, *rows = [line for line in text.splitlines() if line.startswith("|")]
    assert header == "| metric | ProMP linear | VMP linear | ProMP ReLU | VMP ReLU |"
    assert [row.split(" | ")[0].strip("| ") for row in rows] == [
        *THESIS_ROWS,
        *NEW_ROWS,
        "env steps",
        "wall-clock (min)",
    ]
    assert rows[0] == "| r | 2.00 ± 1.00 | 12.00 ± 1.00 | 2.00 ± 1.00 | 12.00 ± 1.00 |"
    # what the tested policies cost: where their checkpoint stopped (ProMP: 24 steps, 1.5 min); from a
    # checkpoint without those, the budget and minutes where the run logged its wall clock (2 and 3 min)
    assert rows[-2] == "| env steps | 24 | 40 | 24 | 40 |"
    assert rows[-1] == "| wall-clock (min) | 1.50 ± 0.00 | n/a | 1.50 ± 0.00 | 2.50 ± 0.50 |"
    # rows an older test.csv lacks are n/a
    for label, row in zip(NEW_ROWS, rows[len(THESIS_ROWS) : -2]):
        assert row == f"| {label} | n/a | n/a | n/a | 12.00 ± 1.00 |"
    with open(sweep / SUMMARY_CSV, newline="") as file:
        summary = list(csv.DictReader(file))
    assert len(summary) == 4 * (len(THESIS_ROWS) + len(NEW_ROWS) + 2)
    assert {row["seeds"] for row in summary} == {"2"}


def test_sweep_options_retest_every_run_and_mixed_scene_counts_are_named(trained_run, tmp_path, monkeypatch):
    """episodes=, seed= or planner=false ask for another protocol than the tables the runs wrote when they
    finished: every run is tested again with it (they were kept before, silently). A sweep whose tables cover
    different numbers of scenes says so below the summary."""
    import trainers.evaluate as evaluate

    sweep = tmp_path / "sweep"
    cfg = OmegaConf.load(trained_run / RUN_CONFIG)
    for seed, episodes in ((0, 7), (1, 3)):
        run = sweep / f"seed={seed}"
        run.mkdir(parents=True)
        shutil.copy(trained_run / ckpt.CHECKPOINT, run)
        cfg.seed = seed
        OmegaConf.save(cfg, run / RUN_CONFIG)
        (run / TEST_CSV).write_text("metric,mean,std,episodes\n" + f"r,{seed},0.5,{episodes}\n")
    calls = []
    monkeypatch.setattr(
        evaluate, "evaluate_run", lambda run_dir, **kwargs: calls.append((run_dir.name, kwargs))
    )
    text = aggregate_sweep(sweep)
    assert calls == []  # tested already, with the runs' own protocol
    assert (
        "**The runs' tests cover different numbers of scenes** (3 scenes: seed=1; 7 scenes: seed=0)" in text
    )
    for option in ({"planner": False}, {"episodes": 5}, {"seed": 9}):
        calls.clear()
        aggregate_sweep(sweep, **{"episodes": None, "seed": None, "planner": True, **option})
        assert [name for name, _ in calls] == ["seed=0", "seed=1"], option
        assert all(kwargs.items() >= option.items() for _, kwargs in calls)


def test_evaluate_help_lists_every_key(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    shown = capsys.readouterr().out
    for key in ("run", "sweep", "episodes", "seed", "retest", "planner"):
        assert re.search(rf"^  {key} +\S", shown, re.M), key


def test_evaluate_refuses_bad_arguments(trained_run, tmp_path):
    with pytest.raises(SystemExit, match="exactly one of run="):
        main([])
    with pytest.raises(SystemExit, match="exactly one of run="):
        main([f"run={tmp_path}", f"sweep={tmp_path}"])
    with pytest.raises(SystemExit, match="expected key=value, got 'runs/x'"):
        main(["runs/x"])
    with pytest.raises(SystemExit, match="Key 'runs' not in 'EvaluateArgs'"):
        main(["runs=x"])
    with pytest.raises(SystemExit, match=r"episodes \(0\) must be a positive integer"):
        main([f"run={trained_run}", "episodes=0"])
    with pytest.raises(SystemExit, match="Key 'steps' not in 'EvaluateArgs'"):
        main([f"run={trained_run}", "steps=40"])  # the old protocol's key
    with pytest.raises(SystemExit, match=r"seed \(-1\) must be an integer >= 0"):
        main([f"run={trained_run}", "seed=-1"])  # named as typed, not as the run's eval.test_seed
    with pytest.raises(FileNotFoundError, match="not a training run directory"):
        main([f"run={tmp_path}"])


def test_action_slice_without_a_shift_replays_the_actors_own_return(trained_run, monkeypatch, capsys):
    """docs/action_slice.py: a zero shift of the first action is the actor's own episode on every scene."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("action_slice", ROOT / "docs" / "action_slice.py")
    action_slice = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(action_slice)
    argv = ["action_slice.py", str(trained_run), "--add", "--rows", "0", "--values", "0", "0.5"]
    monkeypatch.setattr(sys, "argv", argv)
    action_slice.main()
    out = capsys.readouterr().out
    own = float(re.search(r"; return (-?[\d.]+), success", out).group(1))
    cells = re.search(r"^\| 0 \| (-?[\d.]+) \([\d.]+\) \| (-?[\d.]+) \([\d.]+\) \|$", out, re.M)
    assert cells is not None, out
    assert float(cells.group(1)) == pytest.approx(own, abs=0.006)  # printed to 3 and 2 decimals


def _copy_run(source: Path, target: Path, **changes) -> Path:
    """``source``'s checkpoint, test table and config in ``target``, the config with ``changes`` (dotted keys)."""
    target.mkdir(parents=True)
    for name in (ckpt.CHECKPOINT, TEST_CSV):
        if (source / name).exists():
            shutil.copy(source / name, target / name)
    cfg = OmegaConf.load(source / RUN_CONFIG)
    for key, value in changes.items():
        OmegaConf.update(cfg, key, value)
    OmegaConf.save(cfg, target / RUN_CONFIG)
    return target


def test_sweep_columns_are_the_cells_the_curves_show(trained_run, tmp_path):
    """Runs that differ in more than their seed (here optim.lr) are columns of their own, labelled as in the
    learning curves; they were averaged as two seeds of one cell. A run with a config but no checkpoint yet
    is named below the tables, and a misspelt keyword is refused before anything is tested."""
    evaluate_run(trained_run)  # its test.csv, copied with it
    sweep = tmp_path / "sweep"
    _copy_run(trained_run, sweep / "lr=3e-4")
    _copy_run(trained_run, sweep / "lr=0.1", **{"optim.lr": 0.1})
    unstarted = _copy_run(trained_run, sweep / "lr=1e-3", **{"optim.lr": 1e-3})
    (unstarted / ckpt.CHECKPOINT).unlink()
    hydra_record = sweep / "lr=0.1" / ".hydra"  # hydra's own config.yaml of a run: no run of its own
    hydra_record.mkdir()
    shutil.copy(sweep / "lr=0.1" / RUN_CONFIG, hydra_record / RUN_CONFIG)
    with pytest.raises(TypeError, match=r"\['episode'\]"):
        aggregate_sweep(sweep, episode=100)
    text = aggregate_sweep(sweep)
    header = next(line for line in text.splitlines() if line.startswith("| metric"))
    assert header == "| metric | VMP ReLU, optim.lr=0.0003 | VMP ReLU, optim.lr=0.1 |"
    assert "seeds per cell: {'VMP ReLU, optim.lr=0.0003': 1, 'VMP ReLU, optim.lr=0.1': 1}" in text
    assert "no checkpoint.pt yet** (1): lr=1e-3;" in text
    with open(sweep / SUMMARY_CSV, newline="") as file:
        assert {row["cell"] for row in csv.DictReader(file)} == {
            "VMP ReLU, optim.lr=0.0003",
            "VMP ReLU, optim.lr=0.1",
        }


def test_another_runs_checkpoint_is_refused_by_test_and_train(trained_run, tmp_path):
    """A checkpoint copied from another cell loads into networks of the same shapes: the test used to file
    it under this run's label, and train() continued it as this run and rewrote config.yaml to match."""
    other = _copy_run(trained_run, tmp_path / "other", seed=7, **{"dataset.name": "angle"})
    config = (other / RUN_CONFIG).read_text()
    with pytest.raises(ckpt.CheckpointError, match=r"written by another run.*dataset.name.*seed"):
        evaluate_run(other)
    cfg = OmegaConf.load(other / RUN_CONFIG)
    with pytest.raises(
        ckpt.CheckpointError, match=r"another run: it differs in dataset.name.*seed \(0 there\)"
    ):
        train(cfg, other)
    shorter = OmegaConf.load(trained_run / RUN_CONFIG)
    shorter.collector.total_frames = 20
    with pytest.raises(ValueError, match=r"collector.total_frames \(20\) must be >= 40"):
        train(shorter, trained_run)
    assert (other / RUN_CONFIG).read_text() == config  # nothing was changed


def test_train_takes_a_str_directory_and_gives_the_callers_threads_back(trained_run):
    """The Python API: run_dir as a str (it raised AttributeError after reseeding), and the caller's torch
    thread count restored after the run's ``threads`` setting applied (a notebook stayed single-threaded)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        cfg = OmegaConf.load(trained_run / RUN_CONFIG)
        cfg.threads = 1
        train(cfg, str(trained_run))  # at its budget already: loads, trains nothing
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
