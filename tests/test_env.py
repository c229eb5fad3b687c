"""The via-point semi-MDP (envs.ViaPointEnv) against issue 3: specs, rewards, dynamics, resets, seeding, bad input.

Environments learn from generated l-shape demonstrations (nothing downloaded), in float32 like make_env.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import RewardSum
from torchrl.envs.utils import check_env_specs

import hvmp
from envs import OBSERVATION_LAYOUT, ViaPointConfig, ViaPointEnv, make_env
from hvmp.data import make_lshape

MPS = ("promp", "vmp")
PHASES = ("linear", "relu", "sigmoid", "exp")
COL = {name: i for i, name in enumerate(OBSERVATION_LAYOUT)}


@pytest.fixture(scope="module")
def lshape():
    return make_lshape(n_demos=8, n_steps=100, seed=0).standardize()


@pytest.fixture(scope="module")
def nominal(lshape):
    """The two lower layers, learned once per module."""
    return {"promp": hvmp.ProMP.from_demos(lshape), "vmp": hvmp.VMP.from_demos(lshape)}


def build(lshape, nominal, mp="vmp", phase="relu", n=4, seed=0, **overrides):
    config = ViaPointConfig.from_overrides(**overrides)
    return ViaPointEnv(nominal[mp], phase, lshape, config, batch_size=n, seed=seed)


def dt_action(env, dt):
    """The action component a[2] that gives duration dt."""
    cfg = env.config
    return 2.0 * (dt - cfg.dt_min) / (cfg.dt_max - cfg.dt_min) - 1.0


def random_rollout(env, steps, seed=0):
    """A rollout with uniform actions from a seeded generator (not the env's)."""
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        td["action"] = torch.rand(*env.batch_size, 4, generator=g) * 2 - 1
        td = env.step(td)
        out.append(td["next"].clone())
        td = env.step_mdp(td)
    return out


# -- TorchRL conventions ------------------------------------------------------------------------------------
@pytest.mark.parametrize("mp", MPS)
@pytest.mark.parametrize("phase", PHASES)
@pytest.mark.parametrize("n", [1, 3])
def test_check_env_specs(lshape, nominal, mp, phase, n):
    check_env_specs(build(lshape, nominal, mp, phase, n=n), break_when_any_done="both", seed=1)


def test_keys_shapes_and_dtypes(lshape, nominal):
    env = build(lshape, nominal, n=5)
    td = env.rollout(3, break_when_any_done=False)
    nxt = td["next"]
    assert nxt["observation"].shape == (5, 3, len(OBSERVATION_LAYOUT))
    assert nxt["observation"].dtype == torch.float32
    for key in ("reward", "r_sim", "r_col", "r_goal", "r_speed", "dt"):
        assert nxt[key].shape == (5, 3, 1) and nxt[key].dtype == torch.float32, key
    for key in ("done", "terminated", "truncated", "success", "collision"):
        assert nxt[key].shape == (5, 3, 1) and nxt[key].dtype == torch.bool, key
    assert nxt["n_via"].dtype == torch.int64
    assert td["action"].shape == (5, 3, 4)


def test_make_env_by_name_and_lasa_shapes():
    env = make_env("angle", mp="promp", phase="exp", num_envs=2, seed=0, n_basis=10, k_speed=0.5)
    assert env.batch_size == (2,) and env.config.k_speed == 0.5
    assert isinstance(env.mp, hvmp.ProMP) and env.phase.name == "exp"
    assert env.demos.name == "LASA/Angle"
    # any LASA shape works, and the MP is learned in canonical space
    env = make_env("Snake", num_envs=1, n_basis=10)
    pos = env.demos.positions
    assert abs(float(pos.mean())) < 1e-4 and abs(float(pos.std()) - 1.0) < 1e-2


def test_make_env_accepts_own_demonstrations_and_primitive(lshape, nominal):
    env = make_env(lshape, mp=nominal["promp"], phase="sigmoid", num_envs=2)
    assert env.demos is lshape and isinstance(env.mp, hvmp.ProMP)


# -- dynamics ---------------------------------------------------------------------------------------------
def test_segment_starts_at_the_particle_and_ends_at_the_via_point(lshape):
    # float64: in float32 the conditioned mean misses a via point by up to ~1e-2 when two via points nearly
    # share a phase but lie far apart (an ill-conditioned solve); the design itself is exact
    demos = lshape.to(dtype=torch.float64)
    g = torch.Generator().manual_seed(4)
    for cls in (hvmp.ProMP, hvmp.VMP):
        env = ViaPointEnv(cls.from_demos(demos), "sigmoid", demos, batch_size=8, seed=3)
        td = env.reset()
        for _ in range(2):
            td["action"] = torch.rand(8, 4, generator=g) * 2 - 1
            td = env.step_mdp(env.step(td))
            for i in range(8):
                snap = env.snapshot(i)
                cond = env.mp.condition(snap["via_z"][None], snap["via_y"][None])
                start = cond.mean(snap["via_z"][None, :1])[0, 0]
                torch.testing.assert_close(start, snap["via_y"][0], atol=1e-6, rtol=0)
                if not snap["collision"]:
                    torch.testing.assert_close(snap["segment"][-1], snap["via_y"][1], atol=1e-6, rtol=0)
                    assert torch.equal(snap["position"], snap["segment"][-1])


def test_next_segment_continues_exactly_from_the_particle(lshape, nominal):
    env = build(lshape, nominal, "vmp", "exp", n=16, seed=5, t_max=10.0)
    g = torch.Generator().manual_seed(0)
    env.reset()
    for _ in range(3):
        before = [env.snapshot(i) for i in range(16)]
        action = torch.rand(16, 4, generator=g) * 2 - 1
        env.step(TensorDict({"action": action}, batch_size=[16]))
        for i, b in enumerate(before):
            after = env.snapshot(i)
            if b["success"] or b["collision"]:
                continue  # a finished episode; the asymptotic phases clip z just below 1 there
            # the new segment is conditioned on exactly where the particle was, at exactly its phase
            assert torch.equal(after["via_y"][0], b["position"])
            assert torch.equal(after["via_z"][0], b["z"])
            # the new alpha came with an offset t0 that keeps the phase continuous (eqs. 3.14-3.18)
            z_again = env.phase.phase(b["t"], after["t0"], after["alpha"])
            torch.testing.assert_close(z_again, b["z"], atol=2e-5, rtol=0)


def test_phase_advances_by_the_phase_function(lshape, nominal):
    for phase in PHASES:
        env = build(lshape, nominal, "promp", phase, n=1, seed=0, obstacle_radii=(1e-3, 1e-3))
        env.reset()
        a = torch.tensor([[0.0, 0.0, dt_action(env, 0.3), 0.5]])
        td = env.step(TensorDict({"action": a}, batch_size=[1]))["next"]
        obs = td["observation"][0]
        alpha = env.phase.alpha_standard * (env.config.alpha_range[1] ** 0.5 if env.phase.uses_alpha else 1.0)
        assert obs[COL["t"]].item() == pytest.approx(0.3, abs=1e-6)
        assert obs[COL["alpha_ratio"]].item() == pytest.approx(alpha / env.phase.alpha_standard, rel=1e-5)
        expected = env.phase.phase(torch.tensor(0.3), 0.0, alpha).item()
        assert obs[COL["z"]].item() == pytest.approx(expected, abs=1e-6), phase
        assert td["dt"].item() == pytest.approx(0.3, abs=1e-6)


def test_linear_phase_ignores_alpha_and_z_equals_t(lshape, nominal):
    env = build(lshape, nominal, "vmp", "linear", n=2, seed=0, obstacle_radii=(1e-3, 1e-3))
    env.reset()
    a = torch.tensor([[0.0, 0.0, dt_action(env, 0.4), 1.0], [0.0, 0.0, dt_action(env, 0.4), -1.0]])
    td = env.step(TensorDict({"action": a}, batch_size=[2]))["next"]
    obs = td["observation"]
    torch.testing.assert_close(obs[:, COL["z"]], torch.full((2,), 0.4), atol=1e-6, rtol=0)
    torch.testing.assert_close(obs[:, COL["alpha_ratio"]], torch.ones(2))
    assert (td["r_speed"] == 0).all()


def play(env, obstacle, actions):
    """Reset, place the obstacle at rest, play ``actions`` until the episode ends; the last step's outputs."""
    td = env.reset()
    env.set_obstacle(obstacle)
    for a in actions:
        td["action"] = torch.tensor([a])
        td = env.step_mdp(env.step(td))
        if td["done"].item():
            break
    return td


@pytest.mark.parametrize("mp", MPS)
def test_zero_action_collides_with_an_obstacle_on_the_path_and_a_via_point_avoids_it(lshape, nominal, mp):
    env = build(lshape, nominal, mp, "relu", n=1, seed=0, start_radius=0.0, obstacle_radii=(0.25, 0.25))
    with hvmp.validation(False):
        corner = env.mp.mean(torch.tensor([0.5]))[0]  # the l's corner, on the nominal path
    half = dt_action(env, 0.5)
    td = play(env, corner, [[0.0, 0.0, half, 0.0]] * 3)
    assert td["collision"].item() and not td["success"].item() and td["n_via"].item() == 1
    # a via point at the corner's phase, shifted to the inside of the l, then straight on to the goal
    td = play(env, corner, [[0.6, 0.6, half, 0.0], [0.0, 0.0, half, 0.0]])
    assert td["success"].item() and not td["collision"].item() and td["n_via"].item() == 2


def test_moving_obstacle_and_arena_collisions_stop_the_particle(lshape, nominal):
    env = build(
        lshape,
        nominal,
        "promp",
        "relu",
        n=2,
        seed=0,
        start_radius=0.0,
        obstacle_radii=(0.2, 0.2),
        dp_scale=10.0,
    )
    td = env.reset()
    with hvmp.validation(False):
        on_path = env.mp.mean(torch.tensor([0.3]))[0]
    # row 0: the obstacle drifts onto the path point the particle reaches at t = 0.3; row 1: far away, but the
    # via point is pushed out of the arena
    velocity = torch.tensor([[0.5, 0.0], [0.0, 0.0]])
    env.set_obstacle(torch.stack([on_path - 0.3 * velocity[0], torch.tensor([50.0, 50.0])]), velocity)
    lo, hi = env.arena_low, env.arena_high
    td["action"] = torch.tensor([[0.0, 0.0, dt_action(env, 0.5), 0.0], [1.0, 1.0, dt_action(env, 0.5), 0.0]])
    td = env.step(td)["next"]
    assert td["collision"].all() and td["terminated"].all() and not td["success"].any()
    torch.testing.assert_close(td["r_col"], -torch.ones(2, 1))
    snap0, snap1 = env.snapshot(0), env.snapshot(1)
    hit_obstacle = ((snap0["position"] - snap0["obstacle_position"]) / snap0["obstacle_radii"]).square().sum()
    assert hit_obstacle <= 1.0 and snap0["t"] < 0.5  # stopped at the first sample point inside the ellipse
    assert ((snap1["position"] < lo) | (snap1["position"] > hi)).any()


def test_episode_ends(lshape, nominal):
    env = build(lshape, nominal, "vmp", "relu", n=2, seed=0, obstacle_radii=(1e-3, 1e-3), t_max=0.5)
    td = env.reset()
    env.set_obstacle(torch.tensor([50.0, 50.0]))
    # row 0 finishes the motion in one long step; row 1 runs out of time at slow speed
    td["action"] = torch.tensor([[0.0, 0.0, dt_action(env, 1.0), 0.0], [0.0, 0.0, dt_action(env, 0.5), -1.0]])
    nxt = env.step(td)["next"]
    assert nxt["success"][0].item() and nxt["terminated"][0].item() and not nxt["truncated"][0].item()
    assert not nxt["terminated"][1].item() and nxt["truncated"][1].item()
    assert nxt["done"].all()
    assert nxt["r_goal"][0].item() != 0.0 and nxt["r_goal"][1].item() == 0.0


# -- rewards ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mp", MPS)
@pytest.mark.parametrize("phase", ["linear", "sigmoid"])
def test_reward_terms_follow_eq_3_1_to_3_9(lshape, nominal, mp, phase):
    env = build(lshape, nominal, mp, phase, n=64, seed=2)
    cfg, threshold = env.config, hvmp.chi2_quantile(env.config.confidence, 2)
    g = torch.Generator().manual_seed(1)
    td = env.reset()
    seen_inside = seen_outside = False
    for _ in range(4):
        td["action"] = torch.rand(64, 4, generator=g) * 2 - 1
        td["action"][:16, :2] *= 0.05  # some via points close to the nominal mean: inside
        td = env.step(td)
        nxt = td["next"]
        dp = cfg.dp_scale * td["action"][:, :2].double()
        via_z = torch.stack([env.snapshot(i)["via_z"][1] for i in range(64)])[:, None]
        # r_sim from scratch with the primitive's own marginal (the env interpolates a table)
        with hvmp.validation(False):
            cov = env.mp.cov(via_z)[:, 0].double()
        d2 = hvmp.mahalanobis(dp, torch.zeros_like(dp), cov, squared=True)
        inside = d2 <= threshold
        expected = torch.where(inside, torch.exp(-0.5 * d2), torch.expm1(-0.5 * dp.square().sum(-1) / 0.5**2))
        near = (d2 - threshold).abs() < 1e-2  # the table may flip a via point right on the ellipse
        r_sim = nxt["r_sim"][:, 0].double()
        torch.testing.assert_close(r_sim[~near], expected[~near], atol=2e-4, rtol=1e-3)
        assert ((r_sim > 0) == inside)[~near].all()
        assert (r_sim[inside] <= 1).all() and (r_sim[~inside] > -1).all() and (r_sim[~inside] < 0).all()
        seen_inside |= bool(inside.any())
        seen_outside |= bool((~inside).any())
        # r_col, r_goal, r_speed and their weighted sum
        assert set(nxt["r_col"].unique().tolist()) <= {-1.0, 0.0}
        assert torch.equal(nxt["r_col"] == -1, nxt["collision"])
        assert (nxt["r_goal"][~nxt["success"]] == 0).all()
        assert (nxt["r_goal"].abs() <= 1).all()
        alpha = nxt["observation"][:, COL["alpha_ratio"]] * env.phase.alpha_standard
        expected_speed = -(alpha - env.phase.alpha_standard).abs() if env.phase.uses_alpha else 0 * alpha
        torch.testing.assert_close(nxt["r_speed"][:, 0], expected_speed, atol=1e-5, rtol=1e-5)
        weighted = (
            cfg.k_sim * nxt["r_sim"] + cfg.k_col * nxt["r_col"] + cfg.k_goal * nxt["r_goal"]
        ) + cfg.k_speed * nxt["r_speed"]
        torch.testing.assert_close(nxt["reward"], weighted, atol=1e-5, rtol=1e-5)
        td = env.step_mdp(td)
        td = env.reset(td.set("_reset", nxt["done"])) if nxt["done"].any() else td
    assert seen_inside and seen_outside


def test_goal_reward_scores_the_final_position_at_phase_one(lshape, nominal):
    env = build(lshape, nominal, "promp", "relu", n=2, seed=0, start_radius=0.0, obstacle_radii=(1e-3, 1e-3))
    td = env.reset()
    env.set_obstacle(torch.tensor([50.0, 50.0]))
    # on the nominal goal: inside, r_goal = exp(0) = 1; shifted by 0.5: outside, the Euclidean form
    td["action"] = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.5, 0.0, 1.0, 0.0]])
    nxt = env.step(td)["next"]
    assert nxt["success"].all()
    assert nxt["r_goal"][0].item() == pytest.approx(1.0, abs=1e-3)
    assert nxt["r_goal"][1].item() == pytest.approx(math.expm1(-0.5 * 0.5**2 / 0.5**2), abs=1e-3)


def test_episode_return_with_reward_sum(lshape, nominal):
    env = TransformedEnv(build(lshape, nominal, n=8, seed=0), RewardSum())
    td = env.rollout(20, break_when_any_done=False)
    done = td["next", "done"][..., 0]
    assert done.any()
    for i, j in done.nonzero().tolist():
        previous_end = done[i, :j].nonzero()
        first = int(previous_end[-1]) + 1 if len(previous_end) else 0
        expected = td["next", "reward"][i, first : j + 1].sum()
        assert td["next", "episode_reward"][i, j].item() == pytest.approx(expected.item(), abs=1e-4)
        assert td["next", "n_via"][i, j].item() == j + 1 - first


def test_semi_mdp_discount_recipe(lshape, nominal):
    """TD0 reads steps_to_next_obs from the root; pointing it at ("next", "dt") discounts by gamma^dt."""
    from tensordict.nn import TensorDictModule
    from torchrl.objectives.value import TD0Estimator

    env = build(lshape, nominal, n=6, seed=0)
    td = env.rollout(2, break_when_any_done=False)
    value = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 1), ["observation"], ["state_value"])
    estimator = TD0Estimator(gamma=0.9, value_network=value)
    estimator.set_keys(steps_to_next_obs=("next", "dt"))
    target = estimator.value_estimate(
        estimator.value_network(td.clone()).set(("next", "state_value"), torch.ones(6, 2, 1))
    )
    nxt = td["next"]
    expected = nxt["reward"] + 0.9 ** nxt["dt"] * (~nxt["terminated"]).float()
    torch.testing.assert_close(target, expected, atol=1e-5, rtol=1e-5)


# -- resets and seeding -----------------------------------------------------------------------------------
def test_partial_reset_leaves_other_envs_untouched(lshape, nominal):
    env = build(lshape, nominal, "vmp", "sigmoid", n=4, seed=0, t_max=10.0)
    td = env.reset()
    env.set_obstacle(torch.tensor([50.0, 50.0]))
    td["action"] = torch.tensor([[0.1, 0.0, -0.5, 0.2]]).expand(4, 4).clone()
    td = env.step_mdp(env.step(td))
    before = [env.snapshot(i) for i in range(4)]
    mask = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td.clone().set("_reset", mask))
    for i in (1, 3):
        after = env.snapshot(i)
        for key, value in before[i].items():
            assert torch.equal(after[key], value), key
        torch.testing.assert_close(out["observation"][i], td["observation"][i], atol=0, rtol=0)
    for i in (0, 2):
        assert out["n_via"][i].item() == 0 and out["observation"][i, COL["t"]].item() == 0.0
        assert env.snapshot(i)["z"].item() == 0.0


def test_same_seed_same_episodes(lshape, nominal):
    a = random_rollout(build(lshape, nominal, "promp", "exp", n=6, seed=11), 4)
    b = random_rollout(build(lshape, nominal, "promp", "exp", n=6, seed=11), 4)
    c = random_rollout(build(lshape, nominal, "promp", "exp", n=6, seed=12), 4)
    for x, y in zip(a, b):
        assert (x == y).all()
    assert not torch.equal(a[0]["observation"], c[0]["observation"])


def test_rng_state_round_trip_redraws_the_same_episodes(lshape, nominal):
    # what a checkpoint saves: restoring the generator state makes the next resets draw the same scenes
    env = build(lshape, nominal, "vmp", "relu", n=5, seed=0)
    env.reset()
    state = env.rng_state()
    first = env.reset()["observation"]
    env.reset()
    env.set_rng_state(state)
    torch.testing.assert_close(env.reset()["observation"], first, atol=0, rtol=0)


def test_seed_blocks_draw_what_environments_of_their_own_would(lshape, nominal):
    """Seeds [3, 5, 8] on 6 rows: rows 2i, 2i + 1 meet exactly the episodes of a 2-row environment seeded
    seeds[i] under the same actions, resets included (a block's generator advances only when one of its rows
    starts an episode, not when another block's does). What several runs stepped as one environment rely on."""
    seeds, steps = [3, 5, 8], 12
    blocked = build(lshape, nominal, "vmp", "relu", n=6, seed=seeds)
    actions = torch.rand(steps, 6, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1

    def run(env, actions):
        td, seen, ended = env.reset(), [], torch.zeros(env.batch_size[0])
        for action in actions:
            td["action"] = action
            td, td_next = env.step_and_maybe_reset(td)
            seen += [td["next", "observation"], td_next["observation"]]  # after the step, after any reset
            ended += td["next", "done"].squeeze(-1)
            td = td_next
        return torch.stack(seen), ended

    got, ended = run(blocked, actions)
    assert (ended >= 1).all() and len(set(ended.tolist())) > 1  # episodes ended, at different times
    for i, seed in enumerate(seeds):
        alone, _ = run(build(lshape, nominal, "vmp", "relu", n=2, seed=seed), actions[:, 2 * i : 2 * i + 2])
        torch.testing.assert_close(got[:, 2 * i : 2 * i + 2], alone, atol=0, rtol=0)
    # each block's generator state on its own, for each run's checkpoint
    state = blocked.rng_state(1)
    first = blocked.reset()["observation"][2:4]
    blocked.set_rng_state(state, 1)
    torch.testing.assert_close(blocked.reset()["observation"][2:4], first, atol=0, rtol=0)
    with pytest.raises(ValueError, match="seed: 4 seeds cannot split 6 rows"):
        build(lshape, nominal, "vmp", "relu", n=6, seed=[1, 2, 3, 4])


def test_set_seed_restarts_the_stream_and_scenes_match_across_primitives(lshape, nominal):
    env = build(lshape, nominal, "vmp", "relu", n=5, seed=0)
    env.set_seed(3)
    first = env.reset()["observation"]
    env.reset()
    env.set_seed(3)
    torch.testing.assert_close(env.reset()["observation"], first, atol=0, rtol=0)
    # start and obstacle do not depend on the lower layer or the phase: the same seed, the same scene
    other = build(lshape, nominal, "promp", "exp", n=5, seed=3)
    scene = [COL[k] for k in ("robot_x", "robot_y", "obstacle_x", "obstacle_y", "obstacle_vx", "obstacle_vy")]
    torch.testing.assert_close(other.reset()["observation"][:, scene], first[:, scene], atol=0, rtol=0)


def test_initial_state_distribution(lshape, nominal):
    env = build(lshape, nominal, n=2000, seed=0)
    obs = env.reset()["observation"]
    start = lshape.positions[:, 0].mean(0)
    radius = (obs[:, :2] - start).norm(dim=-1)
    assert radius.max() <= env.config.start_radius + 1e-6 and radius.mean() > 0.5 * env.config.start_radius
    ob = obs[:, [COL["obstacle_x"], COL["obstacle_y"]]]
    assert ((ob >= env.obstacle_box_low - 1e-6) & (ob <= env.obstacle_box_high + 1e-6)).all()
    speed = obs[:, [COL["obstacle_vx"], COL["obstacle_vy"]]].norm(dim=-1)
    assert speed.max() <= env.config.obstacle_speed_max + 1e-6
    state = obs[:, [COL["t"], COL["z"], COL["t0"]]]
    assert (state == 0).all() and (obs[:, COL["alpha_ratio"]] == 1).all()


# -- bad input ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"dt_min": 0.0}, "dt_min"),
        ({"dt_min": -0.1}, "dt_min"),
        ({"dt_min": 0.5, "dt_max": 0.2}, "dt_min"),
        ({"alpha_range": (1.2, 2.0)}, "alpha_range"),
        ({"alpha_range": (0.5, 0.9)}, "alpha_range"),
        ({"alpha_range": (0.0, 2.0)}, "alpha_range"),
        ({"obstacle_radii": (0.5, -0.1)}, "obstacle_radii"),
        ({"obstacle_radii": (0.5,)}, "obstacle_radii"),
        ({"start_radius": -1.0}, "start_radius"),
        ({"arena_margin": float("nan")}, "arena_margin"),
        ({"obstacle_box_phases": (0.7, 0.3)}, "obstacle_box_phases"),
        ({"n_samples": 0}, "n_samples"),
        ({"goal_phase": 1.5}, "goal_phase"),
        ({"t_max": 0.0}, "t_max"),
        ({"confidence": 1.0}, "confidence"),
        ({"k_col": float("inf")}, "k_col"),
        ({"not_a_field": 1}, "not_a_field"),
    ],
)
def test_invalid_configuration_names_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        ViaPointConfig.from_overrides(**overrides)


def test_unknown_names_raise_value_error(lshape, nominal):
    with pytest.raises(ValueError, match="unknown dataset"):
        make_env("no_such_shape")
    with pytest.raises(ValueError, match="unknown mp"):
        make_env(lshape, mp="dmp")
    with pytest.raises(ValueError, match="unknown phase"):
        make_env(lshape, mp=nominal["vmp"], phase="cubic")
    with pytest.raises(ValueError, match="unknown ViaPointConfig field"):
        make_env(lshape, mp=nominal["vmp"], k_similarity=1.0)
    with pytest.raises(ValueError, match="batch_size"):
        ViaPointEnv(nominal["vmp"], "relu", lshape, batch_size=(2, 3))
    with pytest.raises(TypeError, match="mp must be"):
        ViaPointEnv(lshape, "relu", lshape)


def test_bad_actions_raise_clear_errors(lshape, nominal):
    env = build(lshape, nominal, n=3)
    td = env.reset()
    bad = torch.zeros(3, 4)
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td.clone().set("action", bad))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td.clone().set("action", torch.full((3, 4), float("inf"))))
    with pytest.raises(ValueError, match=r"shape \[3, 4\]"):
        env.step(td.clone().set("action", torch.zeros(3, 2)))
    with pytest.raises(ValueError, match="floating-point"):
        env.step(td.clone().set("action", torch.zeros(3, 4, dtype=torch.int64)))
    with pytest.raises(ValueError, match="position must be"):
        env.set_obstacle(torch.zeros(3))


def test_out_of_range_actions_are_clipped(lshape, nominal):
    env_a, env_b = build(lshape, nominal, n=2, seed=4), build(lshape, nominal, n=2, seed=4)
    ta, tb = env_a.reset(), env_b.reset()
    action = torch.tensor([[3.0, -7.0, 2.0, -5.0], [0.5, 1.5, -9.0, 0.0]])
    ta["action"], tb["action"] = action, action.clamp(-1, 1)
    na, nb = env_a.step(ta)["next"], env_b.step(tb)["next"]
    assert (na == nb).all()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_cuda(lshape, nominal):
    env = ViaPointEnv(nominal["vmp"], "relu", lshape, batch_size=64, device="cuda", seed=0)
    td = env.rollout(5, break_when_any_done=False)
    assert td.device.type == "cuda" and td["next", "observation"].isfinite().all()
    check_env_specs(env)
    moved = build(lshape, nominal, n=8).to("cuda")
    assert moved.mp.device.type == "cuda" and moved.rollout(3)["next", "reward"].device.type == "cuda"


def test_reward_terms_are_reward_keys_so_torchrl_transforms_sum_them():
    """The terms sit in the reward spec next to the reward: RewardSum accumulates each per episode, and the
    transformed env still passes check_env_specs."""
    env = make_env("angle", mp="vmp", phase="relu", num_envs=4, seed=0)
    assert set(env.reward_keys) == {"reward", "r_sim", "r_col", "r_goal", "r_speed"}
    keys = ["reward", "r_sim", "r_goal"]
    summed = TransformedEnv(env, RewardSum(in_keys=keys, out_keys=[f"sum_{k}" for k in keys]))
    # seeded: RewardSum copies each term's per-step bounds to its sum (TorchRL 0.15), and check_env_specs's
    # random actions from the global generator make a 3-step r_sim sum leave [-1, 1] for some states (seed 27
    # of a loop over check_env_specs calls), which made this test fail about once in five runs under xdist
    torch.manual_seed(0)
    check_env_specs(summed)
    rollout = summed.rollout(6, break_when_any_done=False)
    for key in keys:
        running = rollout["next", key].cumsum(1)  # [4, 6, 1]; reset where an episode ended
        done = rollout["next", "done"]
        for env_i in range(4):
            ends = done[env_i, :, 0].nonzero().reshape(-1).tolist()
            if not ends:
                torch.testing.assert_close(rollout["next", f"sum_{key}"][env_i], running[env_i])
            else:  # up to the first episode end the sum is the plain running sum
                first = ends[0]
                torch.testing.assert_close(
                    rollout["next", f"sum_{key}"][env_i, : first + 1], running[env_i, : first + 1]
                )


# -- inputs a user passes by hand (a review's findings) ----------------------------------------------------
@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"obstacle_radii": "12"}, r"obstacle_radii must be a pair of numbers, got '12'"),  # not (1.0, 2.0)
        ({"alpha_range": "12"}, r"alpha_range must be a pair of numbers"),
        ({"k_sim": True}, r"k_sim must be a finite number, got True"),
        ({"dt_max": True}, r"dt_max must be positive and finite, got True"),
    ],
)
def test_config_refuses_strings_for_pairs_and_bools_for_numbers(overrides, message):
    with pytest.raises(ValueError, match=message):
        ViaPointConfig.from_overrides(**overrides)


def test_config_takes_numpy_numbers():
    import numpy as np

    assert ViaPointConfig.from_overrides(dt_min=np.float32(0.1)).dt_min == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seed": "12"}, r"seed must be an integer or a sequence of integers, got '12'"),
        ({"seed": [1.7, 2.2]}, r"seed must be an integer or a sequence of integers"),
        ({"num_envs": 0}, r"num_envs must be an integer >= 1, got 0"),
        ({"num_envs": 2.0}, r"num_envs must be an integer >= 1, got 2.0"),
    ],
)
def test_make_env_names_a_bad_seed_or_batch_before_fitting_anything(kwargs, message, monkeypatch):
    # before any work: the lower layer is never fitted
    monkeypatch.setattr(hvmp.VMP, "from_demos", lambda *a, **k: pytest.fail("fitted before checking"))
    with pytest.raises(ValueError, match=message):
        make_env("lshape", **{"num_envs": 2, **kwargs})


def test_make_env_takes_numpy_and_tensor_integers():
    import numpy as np

    a = make_env("lshape", num_envs=np.int64(2), seed=np.int64(3), n_basis=10)
    b = make_env("lshape", num_envs=2, seed=torch.tensor(3), n_basis=10)
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"], rtol=0, atol=0)


def test_make_env_refuses_demonstrations_of_other_than_two_dof_before_fitting(monkeypatch):
    monkeypatch.setattr(hvmp.VMP, "from_demos", lambda *a, **k: pytest.fail("fitted before checking"))
    demos = hvmp.data.Demonstrations(torch.randn(3, 50, 3))
    with pytest.raises(ValueError, match=r"planar: dataset must have 2 dof, got 3"):
        make_env(demos)


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (torch.full((2, 3, 4), float("nan")), r"actions contain NaN or inf"),
        (
            torch.zeros(2, 3, 4, dtype=torch.long),
            r"actions must be a floating-point tensor, got dtype torch.int64",
        ),
    ],
)
def test_simulate_checks_its_actions_as_a_step_does(lshape, nominal, actions, message):
    env = build(lshape, nominal, n=2)
    env.reset()
    with pytest.raises(ValueError, match=message):
        env.simulate(env.get_state(), actions)


def test_a_reset_that_starts_nothing_draws_nothing_in_one_block_or_several(lshape, nominal):
    """A single-seed environment and a block of a multi-seed one advance their generators alike: only when
    one of their rows starts an episode (an all-False _reset advanced the single one before)."""
    alone = build(lshape, nominal, n=2, seed=7)
    pair = build(lshape, nominal, n=4, seed=[5, 7])
    alone.reset(), pair.reset()
    before = alone.rng_state()
    alone.reset(TensorDict({"_reset": torch.zeros(2, 1, dtype=torch.bool)}, batch_size=[2]))
    pair.reset(TensorDict({"_reset": torch.zeros(4, 1, dtype=torch.bool)}, batch_size=[4]))
    assert torch.equal(alone.rng_state(), before)
    a = alone.reset()["observation"]
    b = pair.reset()["observation"][2:]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_gymnasium_view_renders_rgb_arrays():
    import gymnasium

    import envs

    view = gymnasium.make("hvmp/ViaPoint-v0", dataset="lshape", render_mode="rgb_array", n_basis=10)
    view.reset(seed=0)
    view.step(view.action_space.sample())
    frame = view.render()
    assert frame.dtype.name == "uint8"
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 100
    with pytest.raises(ValueError, match=r"render_mode must be None or one of \['rgb_array'\], got 'human'"):
        envs.ViaPointGymEnv(dataset="lshape", render_mode="human", n_basis=10)


def test_seeds_given_as_a_one_shot_iterator_are_read_once():
    a = make_env("lshape", num_envs=2, seed=(s for s in (1, 2)), n_basis=10)
    b = make_env("lshape", num_envs=2, seed=[1, 2], n_basis=10)
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"], rtol=0, atol=0)


def test_a_policy_acting_with_autograd_leaves_no_graph_in_the_state(lshape, nominal):
    """A policy with parameters stepping the environment outside no_grad (TorchRL's rollout adds none) threaded
    its graph through the state, which partial resets kept: 1.7 MiB more per step at N = 256. The dynamics
    are not differentiated; the action is taken as data."""
    env = build(lshape, nominal, n=8)
    weight = torch.ones(4, requires_grad=True)
    td = env.reset()
    for _ in range(6):
        td["action"] = (0.3 * weight).expand(8, 4)
        td = env.step_and_maybe_reset(td)[1]
        assert all(not value.requires_grad for value in env._s.values())
        assert not td["observation"].requires_grad


def test_outputs_are_copies_a_caller_may_write_into(lshape, nominal):
    """Editing what step() returned in place (an episode counter, a done mask) must not change the state the
    next step reads; the outputs used to be views of it (n_via + 100 became the episode's via-point count)."""
    env = build(lshape, nominal, n=4)
    env.reset()
    out = env.rand_step()
    n_via = env._s["n_via"].clone()
    flags = {key: env._s[key].clone() for key in ("success", "collision", "terminated", "truncated")}
    floats = {key: env._s[key].clone() for key in ("path_points", "dt", "reward")}
    out["next", "n_via"].add_(100)
    for key in (*flags, "done"):
        out["next", key].logical_not_()
    for key in ("path_points", "dt", "reward"):
        out["next", key].add_(7.0)
    assert torch.equal(env._s["n_via"], n_via)
    assert all(torch.equal(env._s[key], value) for key, value in flags.items())
    for key, value in floats.items():
        torch.testing.assert_close(env._s[key], value, rtol=0, atol=0)


def test_stepping_before_the_first_reset_is_refused(lshape, nominal):
    env = build(lshape, nominal, n=2)
    with pytest.raises(RuntimeError, match=r"before the first reset\(\)"):
        env.rand_step()
    env.reset()
    env.rand_step()


def test_reset_refuses_keywords_it_would_ignore(lshape, nominal):
    """gymnasium's reset(seed=...) used to be dropped silently: two calls gave different scenes."""
    env = build(lshape, nominal, n=2)
    with pytest.raises(TypeError, match=r"\['seed'\].*env.set_seed"):
        env.reset(seed=123)


def test_a_move_to_the_cpu_it_is_on_keeps_the_seeded_scenes(lshape, nominal):
    """``cpu:0`` is the CPU: the move is a no-op and must not reseed (a collector with device="cpu:0" did)."""
    a, b = build(lshape, nominal, n=4, seed=3), build(lshape, nominal, n=4, seed=3)
    b = b.to("cpu:0")
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"])


def test_numpy_integers_are_taken_and_bad_seeds_batches_and_masks_are_named(lshape, nominal):
    import numpy as np

    assert ViaPointConfig(n_samples=np.int64(8)).n_samples == 8
    assert build(lshape, nominal, n=np.int64(2)).batch_size == torch.Size([2])
    with pytest.raises(ValueError, match="batch_size must be"):
        build(lshape, nominal, n=True)
    with pytest.raises(ValueError, match=r"seed must lie in"):
        build(lshape, nominal, seed=2**64)
    env = build(lshape, nominal, n=2, seed=0)
    first = env.rng_state()
    with pytest.raises(ValueError, match=r"seed must be an integer or None, got 1\.5"):
        env.set_seed(1.5)
    assert torch.equal(env.rng_state(), first)  # refused before any block was seeded
    env.reset()
    with pytest.raises(ValueError, match="_reset must be a bool mask"):
        env.reset(TensorDict({"_reset": torch.ones(2, 1)}, batch_size=[2]))
