"""The test protocol (thesis 4.1) and its tables: per run from the CLI, and the thesis-style sweep aggregate."""

import csv
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from trainers.config import CONFIG_DIR, RUN_CONFIG
from trainers.evaluate import SUMMARY_CSV, SUMMARY_MD, TEST_CSV, TEST_MD, TEST_ROWS, aggregate_sweep, main
from trainers.train import train

ROOT = Path(__file__).resolve().parent.parent
#: the rows of Tables 4.1-4.4, in the thesis's order
THESIS_ROWS = ["r", "r_sim", "r_speed", "r_goal", "r_col", "success rate", "number of via points"]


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


def test_evaluate_cli_writes_the_test_table_deterministically(trained_run):
    command = [sys.executable, "-m", "trainers.evaluate", f"run={trained_run}", "steps=40"]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    table = read_table(trained_run / TEST_CSV)
    assert list(table) == [*THESIS_ROWS, "via points inside"]
    assert 0.0 <= float(table["via points inside"]["mean"]) <= 1.0
    episodes = int(table["r"]["episodes"])
    assert episodes >= 1
    assert 0.0 <= float(table["success rate"]["mean"]) <= 1.0
    assert float(table["number of via points"]["mean"]) >= 1.0
    assert float(table["r_col"]["mean"]) <= 0.0
    markdown = (trained_run / TEST_MD).read_text()
    assert all(f"| {row} |" in markdown for row in THESIS_ROWS)
    assert f"{episodes} episodes in 40 deterministic macro steps" in markdown
    assert markdown in result.stdout
    # fixed seed: the same policy gives the same table
    first = (trained_run / TEST_CSV).read_text()
    main([f"run={trained_run}", "steps=40"])
    assert (trained_run / TEST_CSV).read_text() == first


def test_sweep_aggregate_is_laid_out_like_the_thesis_tables(trained_run, tmp_path):
    """Four cells x two seeds with known test tables: columns in thesis order, mean +/- std over seeds."""
    sweep = tmp_path / "sweep"
    cfg = OmegaConf.load(trained_run / RUN_CONFIG)
    for mp in ("vmp", "promp"):
        for phase in ("relu", "linear"):
            for seed in (0, 1):
                run = sweep / f"mp={mp},phase={phase},seed={seed}"
                run.mkdir(parents=True)
                shutil.copy(trained_run / "checkpoint.pt", run)
                cfg.mp.name, cfg.phase.name, cfg.seed = mp, phase, seed
                OmegaConf.save(cfg, run / RUN_CONFIG)
                # r = 1 + 2 * seed (+ 10 for VMP): mean over seeds 2 (12), std 1
                value = 1 + 2 * seed + (10 if mp == "vmp" else 0)
                rows = "".join(f"{label},{value},0.5,7\n" for label in THESIS_ROWS)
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
        "via points inside",
        "env steps",
        "wall-clock (min)",
    ]
    assert rows[0] == "| r | 2.00 ± 1.00 | 12.00 ± 1.00 | 2.00 ± 1.00 | 12.00 ± 1.00 |"
    # what the runs cost: their budget, and minutes where the run logged its wall clock (2 and 3 min)
    assert rows[-2] == f"| env steps | {' | '.join(['40'] * 4)} |"
    assert rows[-1] == "| wall-clock (min) | n/a | n/a | n/a | 2.50 ± 0.50 |"
    assert rows[-3] == "| via points inside | n/a | n/a | n/a | n/a |"  # these test.csv files predate the row
    with open(sweep / SUMMARY_CSV, newline="") as file:
        summary = list(csv.DictReader(file))
    assert len(summary) == 4 * (len(THESIS_ROWS) + 3)
    assert {row["seeds"] for row in summary} == {"2"}


def test_evaluate_refuses_bad_arguments(trained_run, tmp_path):
    with pytest.raises(SystemExit, match="usage"):
        main([])
    with pytest.raises(SystemExit, match="usage"):
        main([f"run={tmp_path}", f"sweep={tmp_path}"])
    with pytest.raises(SystemExit, match="Key 'runs' not in 'EvaluateArgs'"):
        main(["runs=x"])
    with pytest.raises(ValueError, match=r"eval\.test_steps \(3\) must be an integer >= 10"):
        main([f"run={trained_run}", "steps=3"])  # fewer steps than test environments
    with pytest.raises(FileNotFoundError, match="not a training run directory"):
        main([f"run={tmp_path}"])
