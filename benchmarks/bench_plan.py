"""The reference planner (trainers/plan.py) on every cell of Tables 4.1-4.4, and what it costs.

For each dataset x MP x phase cell of the thesis's four tables this plans the test protocol's scenes
(``eval.test_episodes`` = 300 scenes from ``eval.test_seed`` = 2024, the defaults of configs/train.yaml) with
the planner's defaults (``planner.*``), open loop and receding horizon, and prints r, success, the via points
and path inside the demonstrations, and the cost in ms per scene. The zero action (the nominal motion, no
planning) is the floor. A second table times a batch of 100 scenes, the issue's target (<= 50 ms per scene).

    python benchmarks/bench_plan.py                       # all 16 cells (~10 min on 2 cores)
    python benchmarks/bench_plan.py --cells angle:vmp:relu --scenes 100
    python benchmarks/bench_plan.py --cache runs/plans    # also fill the cache sweeps read the planner r from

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

from trainers.config import CONFIG_DIR, CONFIG_NAME
from trainers.episodes import summarize
from trainers.factory import make_env
from trainers.plan import PlannerConfig, plan_episodes, planner_test

#: the cells of Tables 4.1-4.4: dataset -> the phase function beside the linear phase
TABLES = {"lshape": "relu", "bendedline": "sigmoid", "angle": "relu", "sine": "exp"}


def cells() -> list[tuple[str, str, str]]:
    return [(d, mp, ph) for d, phase in TABLES.items() for mp in ("promp", "vmp") for ph in ("linear", phase)]


def config(dataset: str, mp: str, phase: str, overrides: list[str]):
    with initialize_config_dir(CONFIG_DIR, version_base=None):
        return compose(
            CONFIG_NAME, overrides=[f"dataset={dataset}", f"mp={mp}", f"phase={phase}", *overrides]
        )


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
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    chosen = [tuple(c.split(":")) for c in args.cells] if args.cells else cells()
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
