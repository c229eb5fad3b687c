"""Environment figures for docs/figures: python docs/figures/make_env_figures.py (from the repo root)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import torch

from envs import OBSERVATION_LAYOUT, make_env
from envs.render import plot_episode, render_state, run_episode, save_gif

OUT = Path(__file__).resolve().parent
COL = {name: i for i, name in enumerate(OBSERVATION_LAYOUT)}


def save(fig, name):
    path = OUT / name
    fig.savefig(path, dpi=90, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)
    print(f"{path.name}  {path.stat().st_size / 1024:.0f} KB")


def dodge_policy(env, z_mid=0.5, clearance=0.9):
    """A hand-written policy: one via point 0.9 units away from where the obstacle will be at mid-phase,
    then the goal (the ReLU phase at standard speed has z = t)."""
    cfg = env.config
    dt_mid = 2 * (z_mid - cfg.dt_min) / (cfg.dt_max - cfg.dt_min) - 1

    def policy(obs):
        o = obs[0]
        if o[COL["z"]] > 0.1:
            return torch.tensor([[0.0, 0.0, 1.0, 0.0]])
        obstacle = (
            o[[COL["obstacle_x"], COL["obstacle_y"]]] + o[[COL["obstacle_vx"], COL["obstacle_vy"]]] * z_mid
        )
        away = env.mp.mean(torch.tensor([z_mid]))[0] - obstacle
        return torch.cat([clearance * away / away.norm(), torch.tensor([dt_mid, 0.0])])[None]

    return policy


def environment_figures():
    for mp in ("promp", "vmp"):
        env = make_env("angle", mp=mp, phase="relu", seed=0)
        episode = run_episode(env, dodge_policy(env), seed=1)
        if mp == "vmp":
            env.set_seed(1)
            env.reset()
            ax = render_state(env)
            ax.set_title("the via-point task at reset (LASA Angle, canonical space)")
            save(ax.figure, "fig4_2_environment.png")
            save_gif(env, episode, OUT / "episode_vmp_relu_angle.gif", frames_per_step=5, fps=5)
            print(
                f"episode_vmp_relu_angle.gif  {(OUT / 'episode_vmp_relu_angle.gif').stat().st_size / 1024:.0f} KB"
            )
        axes = plot_episode(
            env,
            episode,
            title=f"{mp.upper() if mp == 'vmp' else 'ProMP'}, ReLU phase, "
            f"LASA Angle, hand-written dodge: " + ("success" if episode.success else "collision"),
        )
        save(axes[0, 0].figure, f"fig4_4_episode_{mp}_relu_angle.png")


environment_figures()
