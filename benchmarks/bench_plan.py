"""The reference planner (trainers/plan.py) on every cell of Tables 4.1-4.4, and what it costs.

For each dataset x MP x phase cell of the thesis's four tables this plans the test protocol's scenes
(``eval.test_episodes`` = 300 scenes from ``eval.test_seed`` = 2024, the defaults of configs/train.yaml) with
the planner's defaults (``planner.*``), open loop and receding horizon, and prints r, success, the via points
and path inside the demonstrations, and the cost in ms per scene. The zero action (the nominal motion, no
planning) is the floor. A second table times a batch of 100 scenes, the issue's target (<= 50 ms per scene).

    python benchmarks/bench_plan.py                       # all 16 cells (~10 min on 2 cores)
    python benchmarks/bench_plan.py --cells angle:vmp:relu --scenes 100
    python benchmarks/bench_plan.py --cache runs/plans    # also fill the cache sweeps read the planner r from
    python benchmarks/bench_plan.py --robustness --cells angle:vmp:relu   # how brittle exact plans are

``--robustness`` replays open-loop plans with Gaussian action noise (sigma 0, 0.01, 0.02, 0.05; 4 draws) in the
true environment, for plans made against the true obstacle and against one inflated by 10-30 % (planning
only), once with canonical via offsets and once in covariance units (docs/quality.md).

Runs with ``torch.set_num_threads(--threads)`` (1 by default: the planner is one process among the sweep's).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform

import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

import envs
from trainers.config import CONFIG_DIR, CONFIG_NAME
from trainers.episodes import summarize
from trainers.factory import make_env
from trainers.plan import PlannerConfig, plan, plan_episodes, planner_test

#: the cells of Tables 4.1-4.4: dataset -> the phase function beside the linear phase
TABLES = {"lshape": "relu", "bendedline": "sigmoid", "angle": "relu", "sine": "exp"}


def cells() -> list[tuple[str, str, str]]:
    return [(d, mp, ph) for d, phase in TABLES.items() for mp in ("promp", "vmp") for ph in ("linear", phase)]


def config(dataset: str, mp: str, phase: str, overrides: list[str]):
    with initialize_config_dir(CONFIG_DIR, version_base=None):
        return compose(
            CONFIG_NAME, overrides=[f"dataset={dataset}", f"mp={mp}", f"phase={phase}", *overrides]
        )


def robustness(dataset: str, mp: str, phase: str, scenes: int, **overrides) -> None:
    """r / success of open-loop plans replayed with action noise, for several planning margins."""
    cfg = config(dataset, mp, phase, [])
    true = envs.make_env(dataset, mp=mp, phase=phase, num_envs=scenes, seed=cfg.eval.test_seed, **overrides)
    true.set_seed(cfg.eval.test_seed)
    true.reset()
    state = true.get_state()
    radii = true.config.obstacle_radii
    sigmas = (0.0, 0.01, 0.02, 0.05)
    print(f"\n# {dataset} {mp} {phase} {overrides or ''}: open-loop plans replayed with action noise "
          f"(r / success over {scenes} test scenes, 4 noise draws)\n")  # fmt: skip
    print("| obstacle inflated for planning | " + " | ".join(f"sigma {s}" for s in sigmas) + " |")
    print("|---|" + "---|" * len(sigmas))
    generator = torch.Generator().manual_seed(0)
    for margin in (0.0, 0.1, 0.2, 0.3):
        inflated = tuple(r * (1 + margin) for r in radii)
        planner_env = envs.make_env(
            dataset, mp=mp, phase=phase, num_envs=1, obstacle_radii=inflated, **overrides
        )
        actions, _ = plan(planner_env, state, PlannerConfig.from_config(cfg))
        cells = []
        for sigma in sigmas:
            results = []
            for _ in range(1 if sigma == 0 else 4):
                noise = sigma * torch.randn(actions.shape, generator=generator, dtype=actions.dtype)
                replay = true.simulate(state, (actions + noise).clamp(-1.0, 1.0))
                results.append(torch.stack([replay["return"].mean(), replay["success"].double().mean()]))
            r, success = torch.stack(results).mean(0).tolist()
            cells.append(f"{r:.2f} / {success:.3f}")
        print(f"| {margin:.0%} | " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cells", nargs="*", help="dataset:mp:phase triples (default: all 16 table cells)")
    parser.add_argument("--scenes", type=int, default=300, help="test scenes per cell (eval.test_episodes)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--cache", default=None, help="plan_cache_dir to fill (default: no cache, always plan)"
    )
    parser.add_argument("--timing-scenes", type=int, default=100)
    parser.add_argument("--robustness", action="store_true", help="the action-noise study instead")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    chosen = [tuple(c.split(":")) for c in args.cells] if args.cells else cells()
    if args.robustness:
        for dataset, mp, phase in chosen:
            robustness(dataset, mp, phase, args.scenes)
            robustness(dataset, mp, phase, args.scenes, dp_units="covariance", dp_scale=3.0, dp_floor=0.5)
        return
    print(f"# planner on the test scenes ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{args.threads} torch thread(s), torch {torch.__version__})\n")  # fmt: skip
    print("| cell | zero action r / success | open loop r | open loop success | receding r | receding success "
          "| via inside | path inside band | open loop ms/scene | receding ms/scene |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for dataset, mp, phase in chosen:
        results = {}
        for receding in (False, True):
            cfg = config(
                dataset, mp, phase, [f"eval.test_episodes={args.scenes}", f"planner.receding={receding}"]
            )
            with open_dict(cfg):
                cfg.plan_cache_dir = args.cache
            episodes = planner_test(cfg)
            results[receding] = (summarize(episodes), float(episodes["ms_per_scene"]))
        env = make_env(cfg, num_envs=args.scenes, seed=cfg.eval.test_seed)
        env.set_seed(cfg.eval.test_seed)
        env.reset()
        zero = env.simulate(env.get_state(), torch.zeros(args.scenes, 50, 4))
        (open_s, open_ms), (rec_s, rec_ms) = results[False], results[True]
        print(f"| {dataset} {mp} {phase} | {zero['return'].mean():.2f} / {zero['success'].float().mean():.2f} "
              f"| {open_s['episode_return'][0]:.2f} ± {open_s['episode_return'][1]:.2f} | {open_s['success'][0]:.3f} "
              f"| {rec_s['episode_return'][0]:.2f} ± {rec_s['episode_return'][1]:.2f} | {rec_s['success'][0]:.3f} "
              f"| {rec_s['via_inside'][0]:.2f} | {rec_s['path_inside'][0]:.2f} | {open_ms:.1f} | {rec_ms:.1f} |",
              flush=True)  # fmt: skip

    print(f"\n# cost at a batch of {args.timing_scenes} scenes (target <= 50 ms per scene)\n")
    print("| cell | open loop ms/scene | receding ms/scene |")
    print("|---|---|---|")
    for dataset, mp, phase in chosen[:: max(1, len(chosen) // 4)]:
        cfg = config(dataset, mp, phase, [])
        env = make_env(cfg, num_envs=args.timing_scenes, seed=0)
        costs = []
        for receding in (False, True):
            planner = dataclasses.replace(PlannerConfig.from_config(cfg), receding=receding)
            costs.append(float(plan_episodes(env, planner, seed=0, max_steps=50)["ms_per_scene"]))
        print(f"| {dataset} {mp} {phase} | {costs[0]:.1f} | {costs[1]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
