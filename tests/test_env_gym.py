"""The gymnasium view (envs.ViaPointGymEnv): the checkers, registration, and that it is the same task."""

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs
from envs import ENV_ID, ViaPointGymEnv, make_env


def check_quietly(check, env):
    """Run a checker; the only warnings allowed are about the deliberately unbounded observation space."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check(env)
    unexpected = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not unexpected


@pytest.mark.parametrize(("mp", "phase"), [("vmp", "relu"), ("promp", "sigmoid"), ("vmp", "linear")])
def test_gymnasium_env_checker(mp, phase):
    env = gymnasium.make(ENV_ID, dataset="lshape", mp=mp, phase=phase, n_basis=10)
    check_quietly(check_env, env.unwrapped)


def test_stable_baselines3_env_checker():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    check_quietly(sb3_checker.check_env, ViaPointGymEnv(dataset="lshape", n_basis=10))


def test_registered_id_takes_the_make_env_keywords():
    envs.register()  # idempotent: importing envs registered it already
    env = gymnasium.make(ENV_ID, dataset="lshape", mp="promp", phase="exp", n_basis=10, k_speed=0.5)
    inner = env.unwrapped.env
    assert inner.demos.name == "l-shape" and inner.phase.name == "exp" and inner.config.k_speed == 0.5
    obs, info = env.reset(seed=0)
    assert obs.shape == (10,) and obs.dtype == np.float32 and info == {}
    env.close()


def test_same_task_as_the_torchrl_env():
    """Same seed, same actions: the view reproduces the batched environment exactly (shared dynamics)."""
    view = ViaPointGymEnv(dataset="lshape", mp="vmp", phase="sigmoid", n_basis=10)
    batched = make_env("lshape", mp="vmp", phase="sigmoid", num_envs=1, n_basis=10, seed=5)
    obs, _ = view.reset(seed=5)
    td = batched.reset()
    np.testing.assert_array_equal(obs, td["observation"][0].numpy())
    rng = np.random.default_rng(0)
    for _ in range(6):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        obs, reward, terminated, truncated, info = view.step(action)
        td["action"] = torch.from_numpy(action)[None]
        nxt = batched.step(td)["next"]
        np.testing.assert_array_equal(obs, nxt["observation"][0].numpy())
        assert reward == pytest.approx(nxt["reward"].item(), abs=1e-6)
        for key in ("r_sim", "r_col", "r_goal", "r_speed", "dt"):
            assert info[key] == pytest.approx(nxt[key].item(), abs=1e-6), key
        assert info["success"] == nxt["success"].item() and info["collision"] == nxt["collision"].item()
        assert info["n_via"] == nxt["n_via"].item()
        assert (terminated, truncated) == (nxt["terminated"].item(), nxt["truncated"].item())
        if terminated or truncated:
            break
        td = batched.step_mdp(td.set("next", nxt))


def test_bad_input():
    env = ViaPointGymEnv(dataset="lshape", n_basis=10)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match="num_envs"):
        ViaPointGymEnv(dataset="lshape", num_envs=4)
    with pytest.raises(ValueError, match="dt_min"):
        gymnasium.make(ENV_ID, dataset="lshape", dt_min=0.0)


def test_the_gymnasium_view_uses_the_public_environment_api_only():
    """The view and the renderer are clients of ViaPointEnv like any other: no private member of it is used."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "envs"
    for name in ("gym.py", "render.py"):
        source = (root / name).read_text()
        assert not re.search(r"\benv\._[a-z]", source), name
        assert not re.search(r"\._(s|advance|reset_state|check_action|observation)\b", source), name
