"""trainers.plot: learning curves read back what the trainer's logger wrote, average seeds per cell, keep one
colour per cell across panels; the command draws a sweep's curves and an episode per checkpointed run.

Runs are synthetic but laid out by the trainer's own parts (hydra's composed config saved as the trainer
saves it, rows written by ``trainers.factory.make_logger``), so the layout cannot drift from the trainer's.
"""

import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from matplotlib.colors import to_rgba
from omegaconf import OmegaConf
from PIL import Image

import hvmp.plot as hp
from trainers import checkpoint as ckpt
from trainers import plot as tp
from trainers.config import CONFIG_DIR, RUN_CONFIG
from trainers.factory import make_actor, make_env, make_logger

STEPS = np.arange(100, 600, 100)
SMALL = {"network.hidden_sizes": "[16,16]", "eval.max_episode_steps": 5}


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def composed(**overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("train", overrides=[f"{k}={v}" for k, v in {**SMALL, **overrides}.items()])


def curve(metric: str, dataset: str, mp: str, seed: int) -> np.ndarray:
    """The synthetic value of ``metric`` at STEPS: distinct per dataset, cell and seed."""
    offset = {"angle": 0.0, "lshape": 10.0}[dataset] + {"promp": 0.0, "vmp": 1.0}[mp] + 0.25 * seed
    scale = {"episode_length": 1e-3, "episode_return": 1e-2, "success_rate": 1e-4}[metric]
    return offset * scale * 100 + scale * STEPS


def make_run(root, dataset="angle", mp="vmp", seed=0, evaluate=False, **overrides):
    """A run directory with the trainer's config.yaml and train/ (and eval/) rows from its CSV logger."""
    cfg = composed(dataset=dataset, mp=mp, seed=seed, **overrides)
    run = root / f"dataset={dataset},mp={mp},seed={seed}"
    run.mkdir(parents=True)
    OmegaConf.save(cfg, run / RUN_CONFIG, resolve=True)
    logger = make_logger(cfg, run)
    for i, step in enumerate(STEPS):
        values = {m: float(curve(m, dataset, mp, seed)[i]) for m in tp.CURVES}
        row = {"train/loss_actor": 1.0, **{f"train/{m}": value for m, value in values.items()}}
        if evaluate and step % 200 == 0:
            row.update({f"eval/{m}": value for m, value in values.items()})
        logger.log_metrics(row, step=int(step))
    logger.close()
    # hydra's own record of the launch: a config.yaml that is not a run
    (run / ".hydra").mkdir()
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    return run


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """2 datasets x 2 MPs x 2 seeds."""
    root = tmp_path_factory.mktemp("sweep")
    for dataset in ("angle", "lshape"):
        for mp in ("promp", "vmp"):
            for seed in (0, 1):
                make_run(root, dataset, mp, seed, evaluate=True)
    return root


# -- reading ----------------------------------------------------------------------------------------------
def test_find_runs_finds_run_directories_and_skips_hydras_record(sweep):
    runs = tp.find_runs(sweep)
    assert len(runs) == 8
    assert all((run / RUN_CONFIG).is_file() and not run.name.startswith(".") for run in runs)
    assert tp.find_runs(runs[0]) == [runs[0]]  # a run directory is a sweep of one
    with pytest.raises(FileNotFoundError, match="not a directory"):
        tp.find_runs(sweep / "missing")


def test_read_scalars_returns_what_the_trainers_logger_wrote(sweep):
    run = sweep / "dataset=angle,mp=vmp,seed=1"
    curves = tp.read_scalars(run)
    assert set(curves) == {*tp.CURVES, "loss_actor"}
    for metric in tp.CURVES:
        np.testing.assert_array_equal(curves[metric][:, 0], STEPS)
        np.testing.assert_allclose(curves[metric][:, 1], curve(metric, "angle", "vmp", 1), rtol=1e-15)
    np.testing.assert_array_equal(tp.read_scalars(run, "eval")["success_rate"][:, 0], [200, 400])
    assert tp.read_scalars(run, "test") == {}


def test_seed_band_is_mean_and_population_std_over_the_seeds_logged_at_each_step():
    a = np.array([[0, 1.0], [10, 2.0], [20, 3.0]])
    b = np.array([[0, 3.0], [10, 6.0]])  # stopped early
    steps, mean, std, count = tp.seed_band([a, b])
    np.testing.assert_array_equal(steps, [0, 10, 20])
    np.testing.assert_allclose(mean, [2.0, 4.0, 3.0])
    np.testing.assert_allclose(std, [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(count, [2, 2, 1])
    with pytest.raises(ValueError, match="at least one seed"):
        tp.seed_band([])


# -- learning curves --------------------------------------------------------------------------------------
def test_learning_curves_average_seeds_per_cell_in_a_metric_by_dataset_grid(sweep):
    axes = tp.plot_learning_curves(sweep)
    assert axes.shape == (3, 2)
    fig = axes[0, 0].figure
    image = hp.figure_to_array(fig)
    w, h = fig.get_size_inches() * fig.dpi
    assert image.shape == (round(h), round(w), 4) and image[..., :3].std() > 10.0
    assert [ax.get_title() for ax in axes[0]] == ["angle", "lshape"]
    assert [ax.get_ylabel() for ax in axes[:, 0]] == list(tp.CURVES.values())
    assert all(ax.get_xlabel() == "env steps" for ax in axes[-1])
    labels = {"ProMP ReLU (2 seeds): mean ± std", "VMP ReLU (2 seeds): mean ± std"}
    for col, dataset in enumerate(("angle", "lshape")):
        for row, metric in enumerate(tp.CURVES):
            ax = axes[row, col]
            assert {line.get_label() for line in ax.lines} == labels
            for mp, name in (("promp", "ProMP"), ("vmp", "VMP")):
                line = next(line for line in ax.lines if line.get_label().startswith(name))
                seeds = np.stack([curve(metric, dataset, mp, s) for s in (0, 1)])
                np.testing.assert_array_equal(line.get_xdata(), STEPS)
                np.testing.assert_allclose(line.get_ydata(), seeds.mean(0), rtol=1e-12)
    # one colour per cell, the same in every panel: ProMP green, VMP blue as in the thesis
    colors = {line.get_label(): to_rgba(line.get_color()) for ax in axes.flat for line in ax.lines}
    assert len(set(colors.values())) == 2
    for ax in axes.flat:
        assert {line.get_label(): to_rgba(line.get_color()) for line in ax.lines} == colors
    assert axes[2, 0].get_ylim() == pytest.approx((-0.03, 1.03))
    assert set(t.get_text() for t in fig.legends[-1].texts) == labels


def test_a_setting_that_differs_between_runs_makes_its_own_cell(tmp_path):
    for seed in (0, 1, 2):
        make_run(tmp_path / "low", seed=seed)
        make_run(tmp_path / "high", seed=seed, **{"+env.overrides.k_speed": 0.5})
    axes = tp.plot_learning_curves(tmp_path)
    assert axes.shape == (3, 1)
    assert {line.get_label() for line in axes[0, 0].lines} == {
        "VMP ReLU, env.overrides.k_speed=default (3 seeds): mean ± std",
        "VMP ReLU, env.overrides.k_speed=0.5 (3 seeds): mean ± std",
    }


def test_runs_continued_to_different_budgets_stay_one_cell(tmp_path):
    make_run(tmp_path, seed=0, **{"collector.total_frames": 32000})
    make_run(tmp_path, seed=1, **{"collector.total_frames": 64000})
    axes = tp.plot_learning_curves(tmp_path)
    assert {line.get_label() for line in axes[0, 0].lines} == {"VMP ReLU (2 seeds): mean ± std"}


def test_how_a_run_was_executed_does_not_split_its_cell(tmp_path):
    """A run trained alone (compiled) and one trained by the batched launcher (saved compile.enabled=false,
    two threads) learned the same cell: one curve, not two."""
    make_run(tmp_path, seed=0, **{"compile.enabled": "true", "threads": 1})
    make_run(tmp_path, seed=1, **{"compile.enabled": "false", "threads": 2, "collector.batch_runs": "true"})
    axes = tp.plot_learning_curves(tmp_path)
    assert {line.get_label() for line in axes[0, 0].lines} == {"VMP ReLU (2 seeds): mean ± std"}


def test_bookkeeping_settings_do_not_split_a_cell(tmp_path):
    """Where a run logged, checkpointed and cached plans, and when it was evaluated, are not what it learned:
    trainers.evaluate files such runs as one cell, and so does the plot (an audit found two)."""
    make_run(tmp_path, seed=0)
    make_run(
        tmp_path,
        seed=1,
        **{
            "checkpoint.interval": 40,
            "plan_cache_dir": tmp_path / "plans",
            "eval.interval": 400,
            "device": "cpu",
        },
    )
    axes = tp.plot_learning_curves(tmp_path)
    assert {line.get_label() for line in axes[0, 0].lines} == {"VMP ReLU (2 seeds): mean ± std"}


def test_a_torn_last_line_of_a_live_run_is_skipped(tmp_path):
    """A run killed mid-write (not resumed yet, which would drop the line) still plots from its whole rows."""
    run = make_run(tmp_path)
    path = run / "logs" / "scalars" / "train" / "success_rate.csv"
    whole = tp.read_scalars(run)["success_rate"]
    path.write_text(path.read_text() + "4020")  # the step of a row whose value was never written
    np.testing.assert_array_equal(tp.read_scalars(run)["success_rate"], whole)


def test_learning_curves_need_csv_logs(tmp_path):
    cfg = composed()
    (tmp_path / "run").mkdir()
    OmegaConf.save(cfg, tmp_path / "run" / RUN_CONFIG, resolve=True)
    with pytest.raises(FileNotFoundError, match="logger=csv"):
        tp.plot_learning_curves(tmp_path)


# -- the command ---------------------------------------------------------------------------------------------
def test_command_writes_the_curves_of_a_sweep(sweep, capsys):
    tp.main([f"dir={sweep}", "episodes=false"])
    for name in ("learning_curves.png", "eval_curves.png"):
        with Image.open(sweep / name) as image:
            assert image.size[0] > 400 and image.size[1] > 400
    out = capsys.readouterr().out
    assert "learning_curves.png" in out and "eval_curves.png" in out
    assert not list(sweep.rglob("episode.*"))


def test_command_refuses_curves_no_run_logged(sweep):
    with pytest.raises(
        SystemExit, match=r"curves=episode_return,bogus: no run logged bogus \(logged: .*episode_return"
    ):
        tp.main([f"dir={sweep}", "episodes=false", "curves=episode_return,bogus"])


def test_command_draws_an_episode_of_each_checkpointed_run(tmp_path, capsys):
    run = make_run(tmp_path, dataset="lshape", mp="vmp", seed=0)
    bare = make_run(tmp_path, dataset="lshape", mp="promp", seed=0)
    cfg = composed(dataset="lshape")
    actor = make_actor(cfg, make_env(cfg, num_envs=1, seed=0), torch.device("cpu"))
    ckpt.save_checkpoint({"actor": actor.state_dict()}, run / ckpt.CHECKPOINT)

    tp.main([f"dir={tmp_path}", "frames_per_step=1", "max_steps=2"])
    assert (run / "episode.png").is_file()
    assert not (bare / "episode.png").exists()
    out = capsys.readouterr().out
    assert f"{bare}: no checkpoint.pt" in out
    assert (tmp_path / "learning_curves.png").is_file() and "no eval/ CSV logs" in out
    # the GIF holds the start and one frame per macro step of the episode drawn
    (n_steps,) = re.findall(r"episode\.gif \(\w+, (\d+) via points?\)", out)
    assert 1 <= int(n_steps) <= 2
    with Image.open(run / "episode.gif") as gif:
        assert gif.n_frames == 1 + int(n_steps)


def test_a_checkpoint_of_other_networks_is_refused_naming_the_file(tmp_path):
    run = make_run(tmp_path)
    cfg = composed(**{"network.hidden_sizes": "[8]"})
    actor = make_actor(cfg, make_env(cfg, num_envs=1, seed=0), torch.device("cpu"))
    ckpt.save_checkpoint({"actor": actor.state_dict()}, run / ckpt.CHECKPOINT)
    with pytest.raises(ckpt.CheckpointError, match=r"checkpoint\.pt: does not match"):
        tp.plot_run_episode(run)


def test_command_refuses_a_directory_without_runs(tmp_path):
    with pytest.raises(SystemExit, match="no training runs"):
        tp.main([f"dir={tmp_path}"])


def _checkpoint(run, dataset):
    cfg = composed(dataset=dataset)
    actor = make_actor(cfg, make_env(cfg, num_envs=1, seed=0), torch.device("cpu"))
    ckpt.save_checkpoint({"actor": actor.state_dict()}, run / ckpt.CHECKPOINT)


def test_cell_episodes_draw_each_cells_first_seed_a_row_per_dataset(tmp_path, capsys):
    # angle: two cells (ProMP with two seeds, VMP); lshape: one cell, plus one without a checkpoint
    checkpointed = [
        make_run(tmp_path, "angle", "promp", 0),
        make_run(tmp_path, "angle", "promp", 1),
        make_run(tmp_path, "angle", "vmp", 0),
        make_run(tmp_path, "lshape", "vmp", 0),
    ]
    make_run(tmp_path, "lshape", "promp", 0)
    for run in checkpointed:
        _checkpoint(run, run.name.split(",")[0].split("=")[1])
    axes = tp.plot_cell_episodes(tmp_path, max_steps=2)
    assert axes.shape == (2, 2)
    titles = [ax.get_title().split("\n")[0] for ax in axes.flat if ax.get_visible()]
    assert titles == ["angle: ProMP ReLU", "angle: VMP ReLU", "lshape: VMP ReLU"]
    assert not axes[1, 1].get_visible()
    for ax in axes.flat[:3]:
        n_via = int(re.search(r"(\d+) via", ax.get_title()).group(1))
        assert 1 <= n_via <= 2
        # the path holds the start and at least one visited sample point
        path = next(line for line in ax.lines if line.get_label() == "path")
        assert len(path.get_xdata()) >= 2
    # the same scene in every cell of a row: the dashed start ellipse of the obstacle lies at one place
    starts = [
        next(p for p in ax.patches if p.get_label() == "obstacle at the start").center for ax in axes[0]
    ]
    np.testing.assert_allclose(starts[0], starts[1], rtol=0, atol=1e-12)

    tp.main([f"dir={tmp_path}", "cells_only=true", "max_steps=1"])
    assert (tmp_path / "cell_episodes.png").is_file()
    assert not list(tmp_path.rglob("episode.png"))
    assert "cell_episodes.png" in capsys.readouterr().out


def test_cell_episodes_need_a_checkpoint(tmp_path):
    make_run(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"no run with a checkpoint\.pt among 1 runs"):
        tp.plot_cell_episodes(tmp_path)


def test_episode_path_marks_via_points_by_the_ellipse_test_and_a_collision():
    from envs import make_env as make_task
    from envs.render import plot_episode_path, run_episode

    env = make_task("angle", mp="promp", phase="linear", seed=0)
    # one far via point (outside) on the nominal timing: the particle leaves the demonstrations
    episode = run_episode(env, lambda obs: torch.tensor([[1.0, -1.0, -1.0, 0.0]]), seed=0, max_steps=3)
    ax = plot_episode_path(env, episode)
    labels = {line.get_label() for line in ax.lines}
    assert "via points outside the nominal 95% ellipse" in labels
    assert "via points inside the nominal 95% ellipse" not in labels
    assert ("collision" in labels) == episode.collision
    target = next(line for line in ax.lines if line.get_label().startswith("via points outside"))
    np.testing.assert_allclose(target.get_xydata()[0], episode.snapshots[1]["via_y"][1].numpy(), atol=1e-6)
    with pytest.raises(TypeError, match="episode must be"):
        plot_episode_path(env, "not an episode")


def test_command_draws_several_sweeps_together_into_out(tmp_path, capsys):
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "figures"
    make_run(a, "angle", "promp", 0)
    make_run(b, "angle", "vmp", 0)
    tp.main([f"dir={a}", f"dir={b}", f"out={out}", "episodes=false"])
    assert (out / "learning_curves.png").is_file() and not (a / "learning_curves.png").exists()
    axes = tp.plot_learning_curves([*tp.find_runs(a), *tp.find_runs(b)])
    assert {line.get_label() for line in axes[0, 0].lines} == {
        "ProMP ReLU (1 seed): mean ± std",
        "VMP ReLU (1 seed): mean ± std",
    }
    with pytest.raises(SystemExit, match="out=<dir> is required with several directories"):
        tp.main([f"dir={a}", f"dir={b}"])
    with pytest.raises(SystemExit, match="expected key=value, got"):
        tp.main([str(a)])  # the old positional form says what it wants now


def test_return_curves_draw_the_planners_r_from_the_test_tables_as_a_reference(tmp_path):
    """A cell whose runs' test tables hold the planner's r gets a dashed line at their mean on the return
    panel only, in the cell's colour; a cell without test tables gets none."""
    for seed, planner_r in ((0, 2.5), (1, 3.5)):
        run = make_run(tmp_path, "angle", "vmp", seed)
        (run / "test.csv").write_text(f"metric,mean,std,episodes\nr,1.0,0.1,4\nplanner r,{planner_r},0.5,4\n")
    make_run(tmp_path, "angle", "promp", 0)
    axes = tp.plot_learning_curves(tmp_path)
    returns = axes[list(tp.CURVES).index("episode_return"), 0]
    references = [line for line in returns.lines if "planner r" in line.get_label()]
    assert len(references) == 1 and references[0].get_linestyle() == "--"
    np.testing.assert_allclose(references[0].get_ydata(), [3.0, 3.0])
    vmp_curve = next(line for line in returns.lines if line.get_label().startswith("VMP ReLU (2 seeds)"))
    assert to_rgba(references[0].get_color()) == to_rgba(vmp_curve.get_color())
    for row, metric in enumerate(tp.CURVES):
        if metric != "episode_return":
            assert not [line for line in axes[row, 0].lines if "planner r" in line.get_label()]


@pytest.mark.parametrize("mode", ["online", "offline"])
def test_a_resumed_wandb_run_is_rewound_to_the_checkpoint_online(monkeypatch, tmp_path, mode):
    """Online, the resumed wandb run restarts at the checkpoint's step (resume_from), so a killed process's
    later rows are dropped; offline it is continued as it is (resume="allow")."""
    import trainers.factory as factory

    seen = {}

    class Recorder:
        def __init__(self, **kwargs):
            seen.update(kwargs)

    monkeypatch.setattr(factory, "WandbLogger", Recorder)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=["logger=wandb", f"logger.mode={mode}"])
    # the wandb step saved at the checkpoint, not the env step: TorchRL logs the env step as a metric
    make_logger(cfg, tmp_path, {"id": "abc123", "wandb_step": 17})
    assert seen["reinit"] == "create_new"  # several runs in one process: one wandb run each
    if mode == "online":
        assert seen["resume_from"] == "abc123?_step=17" and seen["resume"] is None and seen["id"] is None
    else:
        assert seen["id"] == "abc123" and "resume_from" not in seen


def test_a_legend_of_long_cell_labels_stays_inside_the_figure(tmp_path):
    """Cells told apart by many keys make labels wider than the figure: they wrap instead of being clipped
    (the legend's full width used to run off both sides of a one-column figure)."""
    keys = {f"+env.overrides.extra_term_{i}": 0.5 for i in range(6)}
    make_run(tmp_path / "plain", seed=0)
    make_run(tmp_path / "keys", seed=0, **keys)
    axes = tp.plot_learning_curves(tmp_path)
    fig = axes[0, 0].figure
    fig.canvas.draw()
    legend = fig.legends[-1]
    assert max(len(t.get_text()) for t in legend.texts) > 150  # the label itself is long
    box = legend.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width, (box, fig.bbox.width)


def test_cell_episodes_take_the_first_checkpointed_seed_and_name_a_wrong_axes_grid(tmp_path, capsys):
    """A cell whose first seed has no checkpoint yet (still starting) shows its next one: the figure used to
    claim there was no checkpoint at all. Axes of the wrong size are named, not a numpy reshape error."""
    make_run(tmp_path, dataset="lshape", seed=0)
    second = make_run(tmp_path, dataset="lshape", seed=1)
    _checkpoint(second, "lshape")
    axes = tp.plot_cell_episodes(tmp_path, max_steps=2)
    assert axes.shape == (1, 1) and axes[0, 0].get_visible()
    _, four = plt.subplots(2, 2)
    with pytest.raises(ValueError, match=r"axes must hold 3 x 1 Axes \(a row per metric"):
        tp.plot_learning_curves(tmp_path, axes=four)


def test_curves_drawn_twice_into_a_callers_figure_keep_its_title_and_one_legend(tmp_path):
    make_run(tmp_path, seed=0)
    fig, axes = plt.subplots(3, 1)
    fig.suptitle("my sweep")
    tp.plot_learning_curves(tmp_path, axes=axes)
    tp.plot_learning_curves(tmp_path, axes=axes)
    assert fig.get_suptitle() == "my sweep"
    assert len(fig.legends) == 1
