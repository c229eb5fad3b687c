"""The test return around a trained policy's first action, on a grid of two action components.

    python docs/action_slice.py RUN_DIR                       # a_dt x a_alpha, the test protocol's 300 scenes
    python docs/action_slice.py RUN_DIR --add --values -0.2 -0.1 0 0.1   # shifts of the actor's own action
    python docs/action_slice.py RUN_DIR --dims 0 1 --values -0.2 0 0.2

Every test scene is played to its end as the test protocol plays it (deterministic actor, the run's
``eval.test_seed`` and ``eval.test_episodes``), except that the first action's components ``--dims`` are set to
each pair of ``--values`` (or, with ``--add``, shifted by it: the scene's own action moved, which keeps what the
actor adapts per scene, e.g. its timing around the obstacle); the actor acts from the second macro step on. The table shows the mean return and
success rate per pair, and the actor's own first action and return: how far the policy's choice sits from the
best nearby one, and whether a cliff lies between them (docs/results.md uses it on Sine ProMP-exp).
"""

from __future__ import annotations

import argparse
import itertools

import torch

from trainers.episodes import run_episodes
from trainers.evaluate import load_policy
from trainers.factory import make_env


class FirstActionSet:
    """The actor, with components ``dims`` of its first call's action replaced by ``values`` (``add``: shifted
    by them, clipped to the action box)."""

    def __init__(self, actor, dims: list[int], values: tuple[float, ...] | None, *, add: bool = False):
        self.actor, self.dims, self.values, self.add, self.calls = actor, dims, values, add, 0
        self.first_action: torch.Tensor | None = None

    def __call__(self, td):
        td = self.actor(td)
        if self.calls == 0:
            if self.values is not None:
                action = td["action"].clone()
                values = torch.tensor(self.values, dtype=action.dtype, device=action.device)
                action[..., self.dims] = (
                    (action[..., self.dims] + values).clamp(-1, 1) if self.add else values
                )
                td["action"] = action
            self.first_action = td["action"].clone()
        self.calls += 1
        return td


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument(
        "--dims", type=int, nargs=2, default=[2, 3], help="action components (2: a_dt, 3: a_alpha)"
    )
    parser.add_argument("--values", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.0])
    parser.add_argument(
        "--rows", type=float, nargs="+", default=None, help="values of the first dim (default: --values)"
    )
    parser.add_argument(
        "--add", action="store_true", help="shift the actor's action by the values, per scene"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg, _, actor = load_policy(args.run_dir, device="cpu")  # the wrapper below has no device of its own
    cfg.env.device = "cpu"
    env = make_env(cfg, num_envs=cfg.eval.test_episodes, seed=cfg.eval.test_seed)

    def play(values):
        policy = FirstActionSet(actor, args.dims, values, add=args.add)
        episodes = run_episodes(env, policy, seed=cfg.eval.test_seed, max_steps=cfg.eval.max_episode_steps)
        return episodes, policy.first_action

    own, first = play(None)
    mean, std = first[..., args.dims].mean(0).tolist(), first[..., args.dims].std(0).tolist()
    print(
        f"{args.run_dir}: {first.shape[0]} test scenes; the actor's first action, components {args.dims}: "
        f"{mean[0]:.3f} ± {std[0]:.3f}, {mean[1]:.3f} ± {std[1]:.3f}; return {own['episode_return'].mean():.3f}, "
        f"success {own['success'].float().mean():.3f}\n"
    )
    rows = args.rows or args.values
    print(f"| a[{args.dims[0]}] \\ a[{args.dims[1]}] | " + " | ".join(f"{v:g}" for v in args.values) + " |")
    print("|---|" + "---|" * len(args.values))
    cells = {}
    for row, column in itertools.product(rows, args.values):
        episodes, _ = play((row, column))
        cells[row, column] = (
            episodes["episode_return"].mean().item(),
            episodes["success"].float().mean().item(),
        )
    for row in rows:
        print(
            f"| {row:g} | "
            + " | ".join(f"{cells[row, v][0]:.2f} ({cells[row, v][1]:.2f})" for v in args.values)
            + " |"
        )
    change = "added to the actor's action of each scene" if args.add else "set on every scene"
    print(f"\ncells: mean return over the test scenes (success rate); the values are {change}")


if __name__ == "__main__":
    main()
