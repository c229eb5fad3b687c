"""This trainer against stable-baselines3's SAC on the same task, in one run on the same machine.

Task: LASA Angle, VMP lower layer, ReLU phase. Both agents use Table A.1's hyperparameters (learning rate 3e-4,
buffer 1e6, learning starts 100, batch 256, entropy coefficient auto from 1, gamma 0.99, tau 0.005, target
entropy 0.25); stable-baselines3 trains on one environment through the gymnasium view with one gradient step
per step, as the thesis did; this trainer runs with ``--preset`` (the tuned ``fast`` preset by default: batched
environments, smaller networks, fewer gradient steps per transition) plus any ``--override``.

Both are evaluated by the same function on the same 100 episodes: ``trainers.episodes.run_episodes`` with
the deterministic policy on a batched environment of 100 reseeded with ``--eval-seed`` each time, every
``--eval-every`` seconds of training and at every budget. The training clock stops while evaluating.

Reported:

(a) wall-clock seconds and environment steps until the evaluation success rate first reaches ``--target``
    (0.95), and how many seeds reach it;
(b) evaluation success rate and return after each wall-clock budget (``--budgets``, seconds), and the
    difference of the returns;
(c) env steps per training second (all steps over all training time, evaluations excluded), the ratio, and
    the return at equal env steps: both agents are also evaluated when they first reach each of
    ``--eval-steps`` env steps (the learning per step, which a faster trainer must keep; a mark an agent
    does not reach within the budget is n/a; with batched environments a mark is evaluated at the first
    batch at or past it).

With ``--seeds 0 1 2`` every agent trains once per seed (one after the other, never side by side) and the
tables show mean ± population std over the seeds (numpy's default, as the test tables), then the per-seed
values. From 3 seeds each, (c) adds the difference of the mean returns at each env-step mark with its 95 %
confidence interval and Welch's p-value. The return at 2000 env steps spreads by ~0.4 from seed to seed, so
3 seeds cannot tell the two trainers' learning per step apart; 8 can bound it (benchmarks/README.md).

Both train with ``torch.set_num_threads(--threads)``. The full comparison takes about twice the largest budget
plus evaluations (about 25 minutes for the default 2/5/10-minute budgets): run it on a quiet machine.
``python benchmarks/bench_train.py --budgets 20 40 --eval-every 10`` is a quick check that it works.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from dataclasses import dataclass, field

import gymnasium
import numpy as np
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase
from torch import nn

import envs
from trainers.allocator import keep_freed_memory
from trainers.config import CONFIG_DIR, resolve_device, validate_config
from trainers.episodes import run_episodes
from trainers.factory import (
    SAC_KEYS,
    compile_env,
    make_collector,
    make_env,
    make_loss,
    make_optimizer,
    make_replay_buffer,
    make_sac_agent,
    make_update,
)

TASK = {"dataset": "angle", "mp": "vmp", "phase": "relu"}
EVAL_EPISODES = 100
#: macro steps after which an unfinished evaluation episode is cut off (episodes end within t_max anyway)
EVAL_MAX_STEPS = 50


@dataclass
class Curve:
    """Evaluations of one agent, in order: (scheduled s, training s, env steps, success rate, mean return)."""

    name: str
    points: list[tuple[float, float, int, float, float]] = field(default_factory=list)
    at_steps: dict[int, float] = field(default_factory=dict)  # env-step mark -> mean return

    def first_reaching(self, target: float) -> tuple[float, int] | None:
        """Training seconds and env steps of the first evaluation with success >= ``target``."""
        for _, seconds, steps, success, _ in self.points:
            if success >= target:
                return seconds, steps
        return None

    def at(self, budget: float) -> tuple[float, float]:
        """Success and return of the evaluation scheduled at ``budget`` training seconds."""
        for mark, _, _, success, episode_return in self.points:
            if mark == budget:
                return success, episode_return
        return math.nan, math.nan


class Schedule:
    """Training clock with evaluations every ``every`` s and at each budget; stops after the last budget.

    ``step_marks`` add evaluations at fixed env-step counts (the first tick at or past each), recorded in
    ``curve.at_steps``: the same step counts for both agents, whatever their speed.
    """

    def __init__(self, curve: Curve, evaluate, every: float, budgets: list[float], step_marks=()):
        self.curve, self.evaluate = curve, evaluate
        self.marks = sorted({*budgets, *np.arange(every, max(budgets), every).tolist()})
        self.step_marks = sorted(step_marks)
        self.trained = 0.0
        self.resumed = time.perf_counter()

    def tick(self, steps: int) -> bool:
        """Call between training iterations; evaluates when due. False once the last budget is reached."""
        elapsed = self.trained + time.perf_counter() - self.resumed
        if self.step_marks and steps >= self.step_marks[0]:
            self.trained = elapsed
            passed = []
            while self.step_marks and self.step_marks[0] <= steps:
                passed.append(self.step_marks.pop(0))
            episode_return = self.evaluate()[1]
            for mark in passed:  # one batch can pass several marks: the same evaluation stands for each
                self.curve.at_steps[mark] = episode_return
            self.resumed = time.perf_counter()
        if elapsed < self.marks[0]:
            return True
        self.trained = elapsed
        while self.marks and self.marks[0] <= elapsed:
            mark = self.marks.pop(0)
        success, episode_return = self.evaluate()
        self.curve.points.append((mark, elapsed, steps, success, episode_return))
        print(
            f"  {self.curve.name:>18}: {elapsed:7.1f} s {steps:8d} steps  success {success:.2f}  return {episode_return:+.2f}"
        )
        self.resumed = time.perf_counter()
        return bool(self.marks)


def evaluator(eval_env, policy, seed: int):
    def evaluate() -> tuple[float, float]:
        episodes = run_episodes(eval_env, policy, seed=seed, max_steps=EVAL_MAX_STEPS)
        return episodes["success"].mean().item(), episodes["episode_return"].mean().item()

    return evaluate


# -- this trainer ------------------------------------------------------------------------------------------
def run_ours(args, eval_env, seed: int) -> Curve:
    """The loop of trainers.train, built from the same factory parts, stopped by the training clock."""
    overrides = [f"{k}={v}" for k, v in TASK.items()] + [f"seed={seed}", "logger=none"]
    if args.preset:
        overrides.append(f"preset={args.preset}")
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("train", overrides=[*overrides, *args.override])
    cfg.collector.total_frames = cfg.collector.frames_per_batch * 10**8  # the clock stops it
    validate_config(cfg)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    env = compile_env(cfg, make_env(cfg, num_envs=cfg.env.num_envs, seed=cfg.seed))
    actor, critic = make_sac_agent(cfg, env, device)
    loss, target_updater = make_loss(cfg, actor, critic)
    update = make_update(cfg, loss, make_optimizer(cfg, loss), target_updater)
    buffer = make_replay_buffer(cfg, device, run_dir=None)
    collector = make_collector(cfg, env, actor, device)
    label = f"hvmp ({args.preset or 'Table A.1'})"
    print(
        f"{label}: num_envs {cfg.env.num_envs}, hidden {list(cfg.network.hidden_sizes)}, "
        f"utd {cfg.optim.utd_ratio}, compile {cfg.compile.enabled}"
    )
    curve = Curve(label)
    schedule = Schedule(
        curve, evaluator(eval_env, actor, args.eval_seed), args.eval_every, args.budgets, args.eval_steps
    )
    frames = updates = 0
    for batch in collector:
        frames += batch.numel()
        buffer.extend(batch.select(*SAC_KEYS).reshape(-1))  # what trainers.train stores
        due = math.floor(max(frames - cfg.collector.init_random_frames, 0) * cfg.optim.utd_ratio) - updates
        for _ in range(due):
            update(buffer.sample().to(device))
        updates += due
        if not schedule.tick(frames):
            break
    collector.shutdown()
    return curve


# -- stable-baselines3 -------------------------------------------------------------------------------------
class SB3Policy(nn.Module):
    """stable-baselines3's deterministic actor as a TorchRL-style policy (reads "observation", writes "action")."""

    def __init__(self, model):
        super().__init__()
        self.model, self.actor = model, model.policy.actor

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        action, _ = self.model.predict(td["observation"].cpu().numpy(), deterministic=True)
        return td.set("action", torch.as_tensor(action, dtype=torch.float32))


def run_sb3(args, eval_env, seed: int) -> Curve:
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    env = gymnasium.make(envs.ENV_ID, **TASK, seed=seed)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=1_000_000,
        learning_starts=100,
        batch_size=256,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto_1.0",
        target_entropy=0.25,
        seed=seed,
        device="cpu",
    )
    curve = Curve("stable-baselines3")
    schedule = Schedule(
        curve,
        evaluator(eval_env, SB3Policy(model), args.eval_seed),
        args.eval_every,
        args.budgets,
        args.eval_steps,
    )

    class Clock(BaseCallback):
        def _on_step(self) -> bool:
            return schedule.tick(self.num_timesteps)

    print("stable-baselines3: 1 env, hidden [256, 256], one gradient step per step")
    model.learn(total_timesteps=10**9, callback=Clock())
    return curve


# -- report ------------------------------------------------------------------------------------------------
def _pm(values: list[float], fmt: str = ".2f") -> str:
    """``mean ± std`` over seeds (population std), or the single value."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return "n/a"
    mean = float(np.mean(finite))
    text = f"{mean:{fmt}}" if len(finite) == 1 else f"{mean:{fmt}} ± {float(np.std(finite)):{fmt}}"
    return text + ("" if len(finite) == len(values) else f" ({len(finite)} of {len(values)})")


def _welch(a: list[float], b: list[float]) -> str:
    """The difference of the two agents' mean returns with its 95 % confidence interval and Welch's t-test
    p-value (seeds as samples; unequal variances), or nothing with fewer than 3 seeds reaching the mark each.
    Learning curves spread widely from seed to seed: 3 seeds can show a 'gap' that 8 seeds dissolve
    (benchmarks/README.md), so read the interval, not the two means."""
    a, b = [x for x in a if math.isfinite(x)], [x for x in b if math.isfinite(x)]
    if min(len(a), len(b)) < 3:
        return ""
    from scipy import stats

    test = stats.ttest_ind(a, b, equal_var=False)
    low, high = test.confidence_interval(0.95)
    return f"; means differ by {np.mean(a) - np.mean(b):+.2f}, 95 % CI [{low:+.2f}, {high:+.2f}], Welch p = {test.pvalue:.2f}"


def _rate(curve: Curve) -> float:
    """Env steps per training second at the last evaluation."""
    _, seconds, steps, _, _ = curve.points[-1]
    return steps / seconds


def report(runs: dict[str, list[Curve]], args) -> None:
    ours, sb3 = runs["hvmp"], runs["sb3"]
    names = (ours[0].name, sb3[0].name)
    print(
        f"\nLASA Angle, VMP, ReLU phase; {platform.processor() or platform.machine()}, torch threads "
        f"{args.threads}; keep_freed_memory={args.kept_memory}; seeds {args.seeds} (mean ± std over seeds)"
    )
    print(f"\n(a) until evaluation success >= {args.target} ({EVAL_EPISODES} fixed-seed episodes)\n")
    print("| agent | wall-clock s | env steps | seeds reaching it |")
    print("|---|---|---|---|")
    for name, curves in zip(names, (ours, sb3)):
        hits = [curve.first_reaching(args.target) for curve in curves]
        seconds = [h[0] if h else math.nan for h in hits]
        steps = [float(h[1]) if h else math.nan for h in hits]
        print(
            f"| {name} | {_pm(seconds, '.0f')} | {_pm(steps, '.0f')} | {sum(h is not None for h in hits)} |"
        )
    print("\n(b) after equal wall-clock budgets\n")
    print("| budget | hvmp success | SB3 success | hvmp return | SB3 return | return difference |")
    print("|---|---|---|---|---|---|")
    for budget in args.budgets:
        a = [curve.at(budget) for curve in ours]
        b = [curve.at(budget) for curve in sb3]
        print(
            f"| {budget:.0f} s | {_pm([x[0] for x in a])} | {_pm([x[0] for x in b])} | {_pm([x[1] for x in a])} "
            f"| {_pm([x[1] for x in b])} | {_pm([x[1] - y[1] for x, y in zip(a, b)])} |"
        )
    print("\n(c) speed, and the return at equal env steps\n")
    rates = [[_rate(curve) for curve in curves] for curves in (ours, sb3)]
    ratios = [x / y for x, y in zip(*rates)]
    print("| | hvmp | stable-baselines3 | ratio hvmp / SB3 |")
    print("|---|---|---|---|")
    print(f"| env steps/s | {_pm(rates[0], '.1f')} | {_pm(rates[1], '.1f')} | {_pm(ratios)} |")
    for mark in args.eval_steps:
        a = [curve.at_steps.get(mark, math.nan) for curve in ours]
        b = [curve.at_steps.get(mark, math.nan) for curve in sb3]
        print(
            f"| return at {mark} env steps | {_pm(a)} | {_pm(b)} | difference {_pm([x - y for x, y in zip(a, b)])}"
            f"{_welch(a, b)} |"
        )
    print("\nper seed: env steps/s hvmp / SB3; return at each env-step mark, hvmp / SB3\n")
    for k, seed in enumerate(args.seeds):
        marks = ", ".join(
            f"{mark}: {ours[k].at_steps.get(mark, math.nan):+.2f} / {sb3[k].at_steps.get(mark, math.nan):+.2f}"
            for mark in args.eval_steps
        )
        print(f"- seed {seed}: {rates[0][k]:.1f} / {rates[1][k]:.1f} ({ratios[k]:.2f}x); {marks}")
    print(f"\n>= 2x stable-baselines3's env steps/s: {'met' if np.mean(ratios) >= 2 else 'missed'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budgets", type=float, nargs="+", default=[120.0, 300.0, 600.0], help="seconds")
    parser.add_argument("--eval-every", type=float, default=15.0, help="training seconds between evaluations")
    parser.add_argument(
        "--eval-steps", type=int, nargs="*", default=[1000, 2000], help="env-step counts evaluated for (c)"
    )
    parser.add_argument("--target", type=float, default=0.95, help="evaluation success rate for (a)")
    parser.add_argument("--preset", default="fast", help="configs/preset/ of this trainer ('' for Table A.1)")
    parser.add_argument("--override", nargs="*", default=[], help="hydra overrides for this trainer")
    parser.add_argument("--agents", nargs="+", default=["hvmp", "sb3"], choices=["hvmp", "sb3"])
    parser.add_argument("--threads", type=int, default=1, help="torch threads, the same for both")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds, one run each")
    parser.add_argument("--eval-seed", type=int, default=12_345)
    parser.add_argument(
        "--keep-freed-memory",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="glibc keeps freed memory for reuse (trainers.allocator), for both agents",
    )
    args = parser.parse_args()
    args.budgets = sorted(args.budgets)
    torch.set_num_threads(args.threads)
    # both agents under the allocator this trainer runs with (configs/train.yaml keep_freed_memory), as they
    # share this process; glibc's setting cannot be undone, so compare without it in another invocation
    args.kept_memory = args.keep_freed_memory and keep_freed_memory()
    eval_env = envs.make_env(**TASK, num_envs=EVAL_EPISODES, seed=args.eval_seed)
    runs: dict[str, list[Curve]] = {agent: [] for agent in args.agents}
    for seed in args.seeds:
        print(f"seed {seed}")
        # the agents alternate seed by seed, so a drift of the machine's speed affects both alike
        if "hvmp" in runs:
            runs["hvmp"].append(run_ours(args, eval_env, seed))
        if "sb3" in runs:
            runs["sb3"].append(run_sb3(args, eval_env, seed))
    if len(runs) == 2:
        report(runs, args)
    else:  # one agent: its rate alone, to set beside another run's
        (curves,) = runs.values()
        rates = [_rate(curve) for curve in curves]
        print(
            f"\n{curves[0].name} (keep_freed_memory={args.kept_memory}): env steps/s {_pm(rates, '.1f')} "
            f"({', '.join(f'{r:.1f}' for r in rates)})"
        )
        for mark in sorted(args.eval_steps):  # the learning per step, comparable across runs of one agent
            returns = [curve.at_steps.get(mark, math.nan) for curve in curves]
            print(f"return at {mark} env steps: {_pm(returns)} ({', '.join(f'{r:.2f}' for r in returns)})")


if __name__ == "__main__":
    main()
