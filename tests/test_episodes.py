"""trainers.episodes: per-episode sums and counts from batched transitions, reset when an episode ends; and
envs.episodes.run_first_episodes, the loop that run_episodes and envs.render.run_episode share.

The shared loop runs on generated l-shape demonstrations (VMP, ReLU phase, 10 basis functions) with fixed
actions; returns are float32 sums compared with ``atol=1e-6``.
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from envs import FIRST_EPISODE, make_env, run_first_episodes
from envs.render import run_episode
from trainers.episodes import EPISODE_FIELDS, EpisodeTracker, episode_metrics, run_episodes, summarize

#: tolerance on float32 returns summed in different orders
ATOL = 1e-6


def transition(
    reward,
    r_sim,
    done,
    n_via,
    success=None,
    collision=None,
    path_inside=None,
    path_mahalanobis=None,
    points=None,
) -> TensorDict:
    """One step of 2 environments, the ``("next", ...)`` entries the tracker reads, ``[2, 1]`` each.

    The path defaults: all 16 sample points executed, inside the band, at Mahalanobis distance 0.5.
    """
    n = len(reward)

    def column(values, dtype=torch.float32):
        return torch.tensor(values, dtype=dtype).reshape(n, 1)

    nxt = {
        "reward": column(reward),
        "r_sim": column(r_sim),
        "r_speed": column([-0.1] * n),
        "r_goal": column([0.0] * n),
        "r_col": column([0.0] * n),
        "done": column(done, torch.bool),
        "success": column(success or [False] * n, torch.bool),
        "collision": column(collision or [False] * n, torch.bool),
        "n_via": column(n_via, torch.int64),
        "path_inside": column(path_inside or [1.0] * n),
        "path_mahalanobis": column(path_mahalanobis or [0.5] * n),
        "path_points": column(points or [16.0] * n),
    }
    return TensorDict({"next": TensorDict(nxt, [n])}, [n])


def test_tracker_sums_each_episode_and_counts_its_via_points_inside_the_ellipse():
    tracker = EpisodeTracker(2)
    # env 0: inside, then outside and done (success); env 1: outside, outside, inside and done (collision)
    assert tracker.update(transition([1.0, 2.0], [0.5, -0.2], [False, False], [1, 1]))["env"].numel() == 0
    first = tracker.update(transition([3.0, 4.0], [-0.3, -0.1], [True, False], [2, 2], success=[True, False]))
    second = tracker.update(
        transition([5.0, 6.0], [0.2, 0.9], [False, True], [1, 3], collision=[False, True])
    )
    torch.testing.assert_close(first["episode_return"], torch.tensor([4.0]))
    torch.testing.assert_close(first["r_sim"], torch.tensor([0.2]))
    torch.testing.assert_close(first["via_inside"], torch.tensor([0.5]))
    assert first["success"].tolist() == [1.0] and first["collision"].tolist() == [0.0]
    torch.testing.assert_close(second["episode_return"], torch.tensor([12.0]))
    torch.testing.assert_close(second["r_speed"], torch.tensor([-0.3]))
    torch.testing.assert_close(second["via_inside"], torch.tensor([1.0 / 3.0]))
    assert second["collision"].tolist() == [1.0] and second["env"].tolist() == [1]
    # env 0 restarted after its episode: its running sums hold only the new step
    torch.testing.assert_close(tracker.sums[0, 0], torch.tensor(5.0))
    torch.testing.assert_close(tracker.inside, torch.tensor([1.0, 0.0]))
    assert tracker.finished.tolist() == [1, 1]


def test_summaries_and_logged_metrics_cover_every_field():
    tracker = EpisodeTracker(2)
    episodes = tracker.update(
        transition([1.0, -1.0], [0.5, -0.5], [True, True], [1, 1], success=[True, False])
    )
    summary = summarize(episodes)
    assert set(summary) == set(EPISODE_FIELDS)
    assert summary["via_inside"] == pytest.approx((0.5, 0.5))
    metrics = episode_metrics("eval", episodes)
    assert metrics["eval/via_inside"] == pytest.approx(0.5)
    assert metrics["eval/path_inside"] == pytest.approx(1.0) and metrics["eval/unfinished_rate"] == 0.0
    assert metrics["eval/success_rate"] == pytest.approx(0.5) and metrics["eval/episodes"] == 2.0
    assert episode_metrics("eval", {name: torch.zeros(0) for name in episodes}) == {}


def test_path_similarity_is_averaged_over_every_executed_path_point():
    tracker = EpisodeTracker(2)
    # env 0: 16 points all inside at distance 1, then 4 points (a collision) none inside at distance 6
    tracker.update(transition([0.0, 0.0], [0.5, 0.5], [False, False], [1, 1], path_mahalanobis=[1.0, 1.0]))
    done = tracker.update(
        transition(
            [0.0, 0.0],
            [0.5, 0.5],
            [True, False],
            [2, 2],
            collision=[True, False],
            path_inside=[0.0, 0.5],
            path_mahalanobis=[6.0, 2.0],
            points=[4.0, 16.0],
        )
    )
    torch.testing.assert_close(done["path_inside"], torch.tensor([16.0 / 20.0]))
    torch.testing.assert_close(done["path_mahalanobis"], torch.tensor([(16.0 * 1.0 + 4.0 * 6.0) / 20.0]))
    assert done["unfinished"].tolist() == [0.0] and done["collision"].tolist() == [1.0]
    # env 1 is still running: cut off now, it is a failure with the path so far (32 points, 24 inside)
    cut = tracker.unfinished(torch.tensor([False, True]))
    assert set(cut) == {*EPISODE_FIELDS, "env", "ordinal"}
    assert cut["env"].tolist() == [1] and cut["ordinal"].tolist() == [0]
    assert cut["unfinished"].tolist() == [1.0] and cut["success"].tolist() == [0.0]
    assert cut["collision"].tolist() == [0.0] and cut["episode_length"].tolist() == [2.0]
    torch.testing.assert_close(cut["path_inside"], torch.tensor([24.0 / 32.0]))
    torch.testing.assert_close(cut["path_mahalanobis"], torch.tensor([1.5]))
    torch.testing.assert_close(cut["episode_return"], torch.tensor([0.0]))
    torch.testing.assert_close(cut["via_inside"], torch.tensor([1.0]))


def test_accumulated_means_equal_the_means_of_the_emitted_episodes():
    """The training loop's sync-free path (accumulate, then drain once per row) logs what the per-episode
    records would: the same means over the same episodes (float32, 1e-6), and nothing once drained."""
    gen = torch.Generator().manual_seed(0)
    steps = []
    for _ in range(40):
        u = torch.rand(6, generator=gen)
        steps.append(
            transition(
                reward=(u[:2] - 0.5).tolist(),
                r_sim=(u[2:4] - 0.3).tolist(),
                done=(u[4:6] > 0.6).tolist(),
                n_via=[1, 2],
                success=(u[:2] > 0.4).tolist(),
                path_inside=u[2:4].tolist(),
                points=[16.0, 8.0],
            )
        )
    by_record, by_sum = EpisodeTracker(2), EpisodeTracker(2)
    records = [by_record.update(step) for step in steps]
    for step in steps:
        by_sum.accumulate(step)
    episodes = {key: torch.cat([r[key] for r in records]) for key in records[0]}
    assert episodes["episode_return"].numel() > 5
    expected = episode_metrics("train", episodes)
    # every episode that ends by itself is finished: the training rows carry no unfinished rate at all
    assert expected.pop("train/unfinished_rate") == 0.0
    got = by_sum.drain_means("train")
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-6), key
    assert by_sum.drain_means("train") == {}


# -- the shared loop ---------------------------------------------------------------------------------------
#: one action [dp_x, dp_y, dt, alpha] per environment, played at every step on the l-shape scenes of seed 1:
#: the first episodes last 1, 8 (cut off: the slowest segments), 1 and 3 steps; with ENDING 1, 1, 1 and 3, so
#: the loop stops after 3 steps.
MIXED = torch.tensor([[0, 0, 1.0, 0], [0, 0, -1.0, 0], [0, 0, 0, 0], [0.5, -0.5, -0.5, 0.3]])
ENDING = MIXED.clone()
ENDING[1] = torch.tensor([0.2, 0.2, 0.5, 0.0])


def constant(actions: torch.Tensor):
    return lambda td: td.set("action", actions.clone())


@pytest.mark.parametrize(("actions", "lengths"), [(MIXED, [1, 8, 1, 3]), (ENDING, [1, 1, 1, 3])])
def test_run_episodes_records_are_the_first_episodes_of_the_shared_loop(demos, actions, lengths):
    env = make_env(demos, mp="vmp", phase="relu", num_envs=4, seed=0, n_basis=10)
    rollout = run_first_episodes(env, constant(actions), seed=1, max_steps=8)
    episodes = run_episodes(env, constant(actions), seed=1, max_steps=8)
    steps = max(lengths)
    assert rollout.batch_size == (4, steps)  # stopped once every first episode had ended, or at max_steps
    first = rollout[FIRST_EPISODE]
    done = rollout["next", "done"][..., 0]
    # the mask is a prefix per environment, up to and including the step that ended its first episode
    assert torch.equal(first, torch.arange(steps) < first.sum(1, keepdim=True))
    assert not first.all()  # environments that ended early went on stepping fresh episodes
    assert first.sum(1).tolist() == lengths
    ended = (done & first).any(1)
    assert ended.tolist() == [n < 8 for n in lengths]
    assert episodes["env"].tolist() == [0, 1, 2, 3] and episodes["ordinal"].tolist() == [0] * 4
    assert episodes["episode_length"].tolist() == [float(n) for n in lengths]
    assert episodes["unfinished"].tolist() == (~ended).float().tolist()
    for key, field in (("reward", "episode_return"), ("r_sim", "r_sim"), ("r_col", "r_col")):
        sums = torch.where(first, rollout["next", key][..., 0], 0.0).sum(1)
        torch.testing.assert_close(episodes[field], sums, atol=ATOL, rtol=0)
    success = (rollout["next", "success"][..., 0] & first & done).any(1)
    assert episodes["success"].tolist() == success.float().tolist()
    torch.testing.assert_close(rollout["action"], actions[:, None].expand(4, steps, 4))


#: a deterministic linear policy tanh(obs W + b): 8 and 10 macro steps on the scenes of seeds 0 and 1
WEIGHTS = 0.5 * torch.randn(10, 4, generator=torch.Generator().manual_seed(0))
BIAS = torch.tensor([0.0, 0.0, -0.8, 0.0])


def _obs_policy(obs: torch.Tensor) -> torch.Tensor:
    return torch.tanh(obs @ WEIGHTS + BIAS)


def _actor() -> TensorDictModule:
    """The same policy as a TorchRL actor."""
    net = nn.Linear(10, 4)
    with torch.no_grad():
        net.weight.copy_(WEIGHTS.T)
        net.bias.copy_(BIAS)
    return TensorDictModule(nn.Sequential(net, nn.Tanh()), in_keys=["observation"], out_keys=["action"])


@pytest.mark.parametrize("kind", ["obs -> action", "actor"])
@pytest.mark.parametrize("seed", [0, 1])
def test_run_episode_records_the_shared_loop_on_one_environment(demos, kind, seed):
    env = make_env(demos, mp="vmp", phase="relu", num_envs=1, seed=0, n_basis=10)
    if kind == "actor":
        policy = shared = _actor()
    else:
        policy, shared = _obs_policy, lambda td: td.set("action", _obs_policy(td["observation"]))
    episode = run_episode(env, policy, seed=seed, max_steps=10)
    rollout = run_first_episodes(env, shared, seed=seed, max_steps=10)[0]
    assert episode.n_steps == rollout.shape[0] > 1 and rollout[FIRST_EPISODE].all()
    assert len(episode.snapshots) == episode.n_steps + 1
    torch.testing.assert_close(episode.actions, rollout["action"].clamp(-1, 1), atol=ATOL, rtol=0)
    assert episode.episode_return == pytest.approx(float(rollout["next", "reward"].sum()), abs=ATOL)
    for key, values in episode.rewards.items():
        torch.testing.assert_close(values, rollout["next", key][:, 0], atol=ATOL, rtol=0)
    assert episode.success == bool(rollout["next", "success"][-1])
    assert episode.collision == bool(rollout["next", "collision"][-1])


def test_the_shared_loop_refuses_bad_actions_and_step_counts(demos):
    env = make_env(demos, mp="vmp", phase="relu", num_envs=4, seed=0, n_basis=10)
    with pytest.raises(ValueError, match=r"actions of shape \[4, 4\], got \[4, 3\]"):
        run_first_episodes(env, constant(torch.zeros(4, 3)), max_steps=3)
    with pytest.raises(ValueError, match="max_steps must be a positive integer, got 0"):
        run_first_episodes(env, constant(torch.zeros(4, 4)), max_steps=0)
