"""envs.render: the state render draws the section 4.2 legend where the environment says things are, a
collision is marked, episodes are recorded faithfully, and the grid, the GIF and the video frames have the
expected size and frame count.

Scenarios are scripted (the obstacle placed by hand, fixed actions) on generated l-shape demonstrations, so
every outcome is known in advance and nothing is downloaded.
"""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from PIL import Image
from tensordict.nn import TensorDictModule
from torch import nn

import hvmp.plot as hp
from envs import make_env
from envs.render import (
    Episode,
    episode_frames,
    episode_times,
    plot_episode,
    render_state,
    run_episode,
    save_gif,
)

#: actions [dp_x, dp_y, dt, alpha] in [-1, 1]: the nominal via point after the mid duration / after the
#: longest one, which reaches the goal phase (the ReLU phase at standard speed is z = t)
NOMINAL_MID = torch.tensor([[0.0, 0.0, 0.0, 0.0]])
TO_GOAL = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
FAR_AWAY = (torch.tensor([50.0, 50.0]), None)  # an obstacle nothing can hit


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def env(demos):
    return make_env(demos, mp="vmp", phase="relu", seed=0, n_basis=10)


def two_steps(obs):
    """Nominal via point at mid duration, then straight to the goal."""
    return NOMINAL_MID if float(obs[0, 3]) < 0.3 else TO_GOAL


@pytest.fixture(scope="module")
def success(env):
    """Two macro steps, no obstacle in the way: success."""
    return run_episode(env, two_steps, seed=1, obstacle=FAR_AWAY)


@pytest.fixture(scope="module")
def crash(env):
    """The nominal motion into an obstacle sitting on it, drifting slowly: a collision in the first step."""
    z_hit = torch.tensor([0.4], dtype=env.mp.dtype)
    centre = env.mp.mean(z_hit)[0]
    return run_episode(env, lambda obs: NOMINAL_MID, seed=1, obstacle=(centre, torch.tensor([0.05, -0.1])))


def assert_image(fig, width_px, height_px):
    image = hp.figure_to_array(fig)
    assert image.shape == (height_px, width_px, 4)
    assert image[..., :3].std() > 10.0
    assert (image[..., :3] < 200).any(-1).mean() > 0.01  # more than 1 % of the pixels carry ink


def legend_texts(legend):
    assert legend is not None
    return [t.get_text() for t in legend.texts]


def labelled(ax, label):
    lines = [line for line in ax.lines if line.get_label() == label]
    assert len(lines) == 1, f"{label!r}: {len(lines)} lines"
    return lines[0]


def xy(line) -> np.ndarray:
    return np.column_stack([line.get_xdata(), line.get_ydata()]).astype(float)


LEGEND_4_2 = {
    "arena",
    "obstacle start box",
    "demonstrations: mean ± 2σ",
    "start",
    "goal",
    "obstacle",
    "conditioned MP, executed: mean ± 2σ",
    "conditioned MP, planned rest: mean ± 2σ",
    "nominal 95% ellipse at the target's phase",
    "via points: step start, target",
    "particle",
}


# -- one state ------------------------------------------------------------------------------------------------
def test_render_of_a_step_draws_the_section_4_2_legend_with_labelled_axes(env, success):
    ax = render_state(env, success.snapshots[1])
    assert_image(ax.figure, 900, 520)
    assert LEGEND_4_2 <= set(legend_texts(ax.get_legend()))
    assert "collision" not in legend_texts(ax.get_legend())
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x", "y")
    assert ax.get_title().startswith("t = ")


def test_render_puts_particle_via_points_and_obstacle_where_the_snapshot_has_them(env, success):
    snap = success.snapshots[1]
    ax = render_state(env, snap)
    np.testing.assert_allclose(xy(labelled(ax, "particle"))[0], snap["position"].numpy(), atol=1e-9)
    np.testing.assert_allclose(
        xy(labelled(ax, "via points: step start, target")), snap["via_y"].numpy(), atol=1e-12
    )
    (obstacle,) = [p for p in ax.patches if p.get_label() == "obstacle"]
    np.testing.assert_allclose(obstacle.center, snap["obstacle_position"].numpy(), atol=1e-12)
    np.testing.assert_allclose(
        [obstacle.width, obstacle.height], 2 * snap["obstacle_radii"].numpy(), atol=1e-12
    )
    # the view is the arena (plus a rim), whatever is drawn
    low, high = snap["arena_low"].numpy(), snap["arena_high"].numpy()
    assert ax.get_xlim()[0] < low[0] and ax.get_xlim()[1] > high[0]
    assert ax.get_ylim()[0] < low[1] and ax.get_ylim()[1] > high[1]


def test_executed_part_ends_where_the_planned_rest_starts_at_the_particle(env, success):
    snap = success.snapshots[1]
    ax = render_state(env, snap)
    executed = xy(labelled(ax, "conditioned MP, executed: mean ± 2σ"))
    rest = xy(labelled(ax, "conditioned MP, planned rest: mean ± 2σ"))
    particle = xy(labelled(ax, "particle"))[0]
    np.testing.assert_allclose(executed[0], snap["via_y"][0].numpy(), atol=1e-6)  # the step's start
    np.testing.assert_allclose(executed[-1], particle, atol=1e-9)
    np.testing.assert_allclose(rest[0], particle, atol=1e-9)


def test_an_instant_inside_a_step_moves_particle_and_obstacle_back_in_time(env, crash):
    snap = crash.snapshots[1]
    t_end = float(snap["t"])
    t = 0.5 * t_end
    ax = render_state(env, snap, t=t)
    cond = env.mp.condition(snap["via_z"], snap["via_y"])
    z = env.phase.phase(torch.tensor(t, dtype=env.mp.dtype), snap["t0"], snap["alpha"])
    np.testing.assert_allclose(xy(labelled(ax, "particle"))[0], cond.mean(z[None])[0].numpy(), atol=1e-9)
    (obstacle,) = [p for p in ax.patches if p.get_label() == "obstacle"]
    expected = snap["obstacle_position"] + snap["obstacle_velocity"] * (t - t_end)
    np.testing.assert_allclose(obstacle.center, expected.numpy(), atol=1e-12)
    assert f"z = {float(z):.2f}" in ax.get_title()
    # the collision happened at the end of the step, not yet at this instant
    assert "collision" not in [line.get_label() for line in ax.lines]


def test_render_of_a_collision_marks_it_at_the_particle(env, crash):
    snap = crash.snapshots[1]
    assert bool(snap["collision"])
    ax = render_state(env, snap)
    marker = labelled(ax, "collision")
    np.testing.assert_allclose(xy(marker)[0], snap["position"].numpy(), atol=1e-9)
    assert marker.get_zorder() > labelled(ax, "particle").get_zorder()  # drawn on top of the particle
    assert "collision" in legend_texts(ax.get_legend())
    assert "COLLISION: hit the obstacle" in ax.get_title()


def test_leaving_the_arena_is_marked_as_a_collision_with_the_arena(demos):
    env = make_env(demos, mp="vmp", phase="relu", seed=0, n_basis=10, dp_scale=4.0)
    episode = run_episode(env, lambda obs: torch.tensor([[1.0, 1.0, 0.0, 0.0]]), seed=1, obstacle=FAR_AWAY)
    assert episode.collision and episode.outcome == "collision"
    ax = render_state(env, episode.snapshots[-1])
    labelled(ax, "collision")
    assert "COLLISION: left the arena" in ax.get_title()


def test_render_of_the_reset_state_has_no_conditioned_primitive(env):
    env.reset()
    ax = render_state(env)  # the env's current state, episode 0
    labels = {line.get_label() for line in ax.lines}
    assert "particle" in labels
    assert not any(label.startswith("conditioned MP") for label in labels)
    assert "before the first via point" in ax.get_title()


def test_render_refuses_bad_input(env, success):
    snap = success.snapshots[1]
    with pytest.raises(ValueError, match="outside the last macro step"):
        render_state(env, snap, t=float(snap["t"]) + 0.1)
    with pytest.raises(ValueError, match="outside the last macro step"):
        render_state(env, snap, t=-0.1)
    with pytest.raises(ValueError, match="before the first step"):
        render_state(env, success.snapshots[0], t=0.2)
    with pytest.raises(TypeError, match="env must be a ViaPointEnv"):
        render_state(object(), snap)


# -- episodes -----------------------------------------------------------------------------------------------
def test_run_episode_records_every_step_and_its_reward_terms(env, success):
    assert isinstance(success, Episode)
    assert (success.n_steps, success.success, success.collision) == (2, True, False)
    assert success.outcome == "success"
    assert len(success.snapshots) == 3 and success.actions.shape == (2, 4)
    torch.testing.assert_close(success.actions[1], TO_GOAL[0].to(success.actions))
    cfg = env.config
    r = success.rewards
    weighted = (
        cfg.k_sim * r["r_sim"]
        + cfg.k_col * r["r_col"]
        + cfg.k_goal * r["r_goal"]
        + cfg.k_speed * r["r_speed"]
    )
    torch.testing.assert_close(r["reward"], weighted, atol=1e-5, rtol=0)
    assert success.episode_return == pytest.approx(float(r["reward"].sum()))
    assert [int(s["n_via"]) for s in success.snapshots] == [0, 1, 2]


def test_run_episode_with_a_seed_replays_the_same_episode(env):
    first = run_episode(
        env, lambda obs: torch.rand(1, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1, seed=7
    )
    again = run_episode(
        env, lambda obs: torch.rand(1, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1, seed=7
    )
    assert first.n_steps == again.n_steps
    for a, b in zip(first.snapshots, again.snapshots):
        torch.testing.assert_close(a["position"], b["position"], atol=0, rtol=0)
        torch.testing.assert_close(a["obstacle_position"], b["obstacle_position"], atol=0, rtol=0)


def test_run_episode_runs_a_torchrl_actor_on_the_observation(env):
    net = nn.Linear(10, 4)
    nn.init.zeros_(net.weight)
    with torch.no_grad():
        net.bias.copy_(TO_GOAL[0])
    actor = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    episode = run_episode(env, actor, seed=1, obstacle=FAR_AWAY)
    assert episode.n_steps == 1 and episode.success
    torch.testing.assert_close(episode.actions[0], TO_GOAL[0])


def test_run_episode_places_the_obstacle_in_the_first_observation(env):
    seen = []

    def policy(obs):
        seen.append(obs.clone())
        return TO_GOAL

    run_episode(env, policy, seed=1, obstacle=(torch.tensor([0.3, -0.2]), torch.tensor([0.1, 0.0])))
    torch.testing.assert_close(seen[0][0, 6:10], torch.tensor([0.3, -0.2, 0.1, 0.0]))


def test_run_episode_refuses_bad_input(env, demos):
    with pytest.raises(ValueError, match="batch_size \\[1\\]"):
        run_episode(make_env(demos, mp="vmp", num_envs=2, n_basis=10), lambda obs: torch.zeros(2, 4))
    with pytest.raises(ValueError, match="4 action values"):
        run_episode(env, lambda obs: torch.zeros(1, 3))
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(env, lambda obs: torch.zeros(1, 4), max_steps=0)
    with pytest.raises(TypeError, match="policy must be callable"):
        run_episode(env, "zeros")


def test_episode_locates_times_and_builds_the_trail(success):
    t1, t2 = float(success.snapshots[1]["t"]), success.duration
    assert [success.locate(t) for t in (0.0, 0.5 * t1, t1, t1 + 1e-3, t2)] == [0, 1, 1, 2, 2]
    trail = success.trail(2)  # everything the particle visited in step 1
    np.testing.assert_allclose(trail[0], success.snapshots[0]["position"].numpy())
    np.testing.assert_allclose(trail[-1], success.snapshots[1]["position"].numpy())
    with pytest.raises(ValueError, match="episode's duration"):
        success.locate(t2 + 0.1)


def test_plot_episode_draws_four_chosen_times_in_a_2x2_grid(env, crash, success):
    axes = plot_episode(env, success)
    assert axes.shape == (2, 2)
    assert_image(axes[0, 0].figure, 1000, 1060)
    quarters = [success.duration * f for f in (0.25, 0.5, 0.75, 1.0)]
    assert [ax.get_title().split(",")[0] for ax in axes.flat] == [f"t = {t:.3f}" for t in quarters]
    assert "success after 2 via points" in axes[0, 0].figure.get_suptitle()
    assert LEGEND_4_2 <= set(legend_texts(axes[0, 0].figure.legends[-1]))

    times = [0.0, 0.1, 0.2, crash.duration]
    axes = plot_episode(env, crash, times)
    assert [ax.get_title().split(",")[0] for ax in axes.flat] == [f"t = {t:.3f}" for t in times]
    assert "collision" in legend_texts(axes[0, 0].figure.legends[-1])
    with pytest.raises(ValueError, match="4 instants"):
        plot_episode(env, crash, [0.1, 0.2])
    with pytest.raises(TypeError, match="run_episode"):
        plot_episode(env, crash.snapshots)


def test_gif_has_one_frame_per_instant_and_holds_the_last(env, success, tmp_path):
    fps, pause, per_step = 5.0, 0.4, 2
    path = save_gif(
        env, success, tmp_path / "episode.gif", frames_per_step=per_step, fps=fps, pause=pause, dpi=40
    )
    times = episode_times(success, per_step)
    assert len(times) == 1 + per_step * success.n_steps
    assert times[-1] == success.duration
    with Image.open(path) as gif:
        assert gif.size == (360, 208)  # 9 x 5.2 inches at 40 dpi
        assert gif.n_frames == len(times)
        durations = []
        for i in range(gif.n_frames):
            gif.seek(i)
            durations.append(gif.info["duration"])
    frame_ms = 1000 / fps
    assert durations == [frame_ms] * (len(times) - 1) + [frame_ms * (1 + round(pause * fps))]
    with pytest.raises(ValueError, match="frames_per_step"):
        save_gif(env, success, tmp_path / "bad.gif", frames_per_step=0)


def test_episode_frames_are_the_gif_instants_as_uint8_rgb(env, success, tmp_path):
    per_step = 3
    frames = episode_frames(env, success, frames_per_step=per_step, dpi=40)
    assert frames.dtype == np.uint8
    assert frames.shape == (1 + per_step * success.n_steps, 3, 208, 360)  # [T, RGB, 5.2 x 9 inches at 40 dpi]
    assert len(frames) == len(episode_times(success, per_step))
    assert (frames < 200).any(1).mean() > 0.01  # every frame carries ink
    moved = np.abs(np.diff(frames.astype(int), axis=0)).sum((1, 2, 3))
    assert (moved > 0).all()  # each frame shows another instant
    # the same pixels as the GIF's frames, up to the GIF's 256-colour palette
    path = save_gif(env, success, tmp_path / "episode.gif", frames_per_step=per_step, pause=0.0, dpi=40)
    with Image.open(path) as gif:
        assert gif.n_frames == len(frames)
        gif.seek(len(frames) - 1)
        last = np.asarray(gif.convert("RGB")).transpose(2, 0, 1).astype(int)
    assert np.abs(last - frames[-1]).mean() < 5.0
    with pytest.raises(ValueError, match="frames_per_step"):
        episode_frames(env, success, frames_per_step=0)
    with pytest.raises(TypeError, match="run_episode"):
        episode_frames(env, success.snapshots)
