"""Where one SAC gradient step spends its time: TorchRL's SACLoss against the same step written in plain torch.

Issue 11 asks to show, with a profile, where TorchRL itself costs time. This script times the phases of
:func:`trainers.factory.make_update` (loss forward, backward, Adam, target update) and, on the same networks,
batch and optimizer settings, a hand-written SAC step (the loss of Haarnoja et al. as LeanRL writes it: two
critics, tanh-Gaussian actor, learned alpha), then prints torch.profiler's top operators of the TorchRL step.
The gap between the two totals is what TorchRL's loss machinery (tensordict plumbing, vmapped critics,
functional parameter swaps) adds on this machine.

    .venv/bin/python benchmarks/profile_update.py                   # Table A.1's 256 x 256, batch 256
    .venv/bin/python benchmarks/profile_update.py --preset quality  # 128 x 128, LayerNorm critics
    .venv/bin/python benchmarks/profile_update.py --quick

Timing: median over ``--repeats`` blocks of ``--steps`` steps each, the variants interleaved block by block,
so that a shared machine's load falls on all alike.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import time

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torch import nn

from trainers import factory

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


def _record(clock: dict[str, float], *marks: float) -> None:
    """Add the four phases' durations between consecutive ``marks`` to ``clock``."""
    for name, start, end in zip(("forward", "backward", "adam", "target"), marks, marks[1:]):
        clock[name] = clock.get(name, 0.0) + end - start


def torchrl_phases(cfg, loss, optimizer, target_updater):
    """The factory's step cut into its phases, each timed with a host clock (CPU: no sync needed)."""

    def step(batch, clock: dict[str, float]):
        t0 = time.perf_counter()
        with factory.gradient_step():  # as make_update's step runs (network.matmul_dtype applies inside)
            losses = loss(batch)
        total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
        t1 = time.perf_counter()
        total.backward()
        t2 = time.perf_counter()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        t3 = time.perf_counter()
        target_updater.step()
        _record(clock, t0, t1, t2, t3, time.perf_counter())

    return step


class PlainSAC:
    """SAC's update in plain torch on copies of the factory's networks (same shapes, same Adam settings)."""

    def __init__(self, cfg, actor, critic, target_entropy: float, matmul_dtype: torch.dtype = torch.float32):
        self.matmul_dtype = matmul_dtype
        self.policy = copy.deepcopy(actor.module[0].module)  # obs -> (loc, scale) backbone
        self.q = nn.ModuleList([copy.deepcopy(critic.module) for _ in range(cfg.loss.num_qvalue_nets)])
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.gamma, self.tau, self.target_entropy = cfg.loss.gamma, cfg.loss.tau, target_entropy
        # three fused Adams as trainers.factory.make_optimizer builds them (actor, critics, alpha)
        groups = [list(self.policy.parameters()), list(self.q.parameters()), [self.log_alpha]]
        self.optimizers = [torch.optim.Adam(group, lr=cfg.optim.lr, fused=True) for group in groups]
        self.online, self.target = list(self.q.parameters()), list(self.q_target.parameters())

    def _net(self, net, x):
        """``net(x)`` with its products in ``matmul_dtype`` under ``torch.autocast`` (the casts that
        trainers.factory.MatmulDtypeMLP makes by hand for its Linears)."""
        if self.matmul_dtype == torch.float32:
            return net(x)
        with torch.autocast(x.device.type, dtype=self.matmul_dtype):
            return net(x).float()

    def _act(self, obs):
        loc, scale = self._net(self.policy[0], obs).chunk(2, -1)
        scale = self.policy[1].scale_mapping(scale).clamp_min(self.policy[1].scale_lb)
        u = loc + scale * torch.randn_like(loc)
        action = torch.tanh(u)
        log_prob = torch.distributions.Normal(loc, scale).log_prob(u) - torch.log1p(-action.square() + 1e-6)
        return action, log_prob.sum(-1, keepdim=True)

    def _qs(self, nets, obs, action):
        x = torch.cat([obs, action], -1)
        return torch.stack([self._net(net, x) for net in nets])

    def step(self, batch, clock: dict[str, float]):
        t0 = time.perf_counter()
        obs, action = batch["observation"], batch["action"]
        nxt = batch["next"]
        alpha = self.log_alpha.exp()
        with torch.no_grad():
            next_action, next_logp = self._act(nxt["observation"])
            target_q = self._qs(self.q_target, nxt["observation"], next_action).min(0).values
            target = nxt["reward"] + self.gamma * (~nxt["terminated"]) * (target_q - alpha * next_logp)
        q_loss = (self._qs(self.q, obs, action) - target).square().mean(1).sum() * 0.5
        # the actor's loss sees the critics as constants (SACLoss uses detached critic parameters there):
        # frozen for that forward, so one backward of the sum gives each network only its own loss's gradient
        for p in self.online:
            p.requires_grad_(False)
        new_action, logp = self._act(obs)
        q_new = self._qs(self.q, obs, new_action).min(0).values
        for p in self.online:
            p.requires_grad_(True)
        actor_loss = (alpha.detach() * logp - q_new).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        total = q_loss + actor_loss + alpha_loss
        t1 = time.perf_counter()
        total.backward()
        t2 = time.perf_counter()
        for optimizer in self.optimizers:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        t3 = time.perf_counter()
        with torch.no_grad():
            torch._foreach_lerp_(self.target, self.online, self.tau)
        _record(clock, t0, t1, t2, t3, time.perf_counter())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="", help="'' (Table A.1's settings) or quality / fast")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--steps", type=int, default=40, help="steps per timed block (default 40)")
    parser.add_argument("--repeats", type=int, default=7, help="timed blocks per variant (default 7)")
    parser.add_argument("--quick", action="store_true", help="a tiny run in seconds: proves the script works")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.repeats = 3, 2
    torch.set_num_threads(args.threads)
    overrides = [f"preset={args.preset}"] if args.preset else []
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("train", overrides=[*overrides, "compile.enabled=false"])
    env = factory.make_env(cfg, num_envs=8, seed=0)
    data = env.rollout(cfg.optim.batch_size // 8 + 1, break_when_any_done=False).reshape(-1)
    batch = data[: cfg.optim.batch_size].exclude("loc", "scale")
    # the configured step first (the profile below is of it), then SACLoss's own two ways with the critics
    critic_modes = {
        "fused": {"loss.fused_critics": True},
        "fused-bf16": {"loss.fused_critics": True, "network.matmul_dtype": "bfloat16"},
        "loop": {"loss.fused_critics": False, "loss.deactivate_vmap": True},
        "vmap": {"loss.fused_critics": False, "loss.deactivate_vmap": False},
    }
    configured_mode = (
        "fused" if cfg.loss.get("fused_critics", False) else ("loop" if cfg.loss.deactivate_vmap else "vmap")
    )
    labels = {
        "fused": "critics fused (loss.fused_critics=true)",
        "fused-bf16": "critics fused, products in bfloat16 (network.matmul_dtype=bfloat16)",
        "loop": "critics in SACLoss's loop (fused_critics=false, deactivate_vmap=true)",
        "vmap": "critics under SACLoss's torch.vmap (fused_critics=false, deactivate_vmap=false)",
    }
    variants = {}
    first_actor = first_critic = target_entropy = None
    for mode in sorted(critic_modes, key=lambda m: m != configured_mode):
        cfg_m = cfg.copy()
        for key, value in critic_modes[mode].items():
            OmegaConf.update(cfg_m, key, value, force_add=True)
        torch.manual_seed(0)
        actor, critic = factory.make_sac_agent(cfg_m, env, torch.device("cpu"))
        loss, target_updater = factory.make_loss(cfg_m, actor, critic)
        if first_actor is None:
            first_actor, first_critic, target_entropy = actor, critic, float(loss.target_entropy)
        name = f"TorchRL SACLoss, {labels[mode]}" + (" (trainers.factory)" if mode == configured_mode else "")
        variants[name] = torchrl_phases(cfg_m, loss, factory.make_optimizer(cfg_m, loss), target_updater)
    variants["plain torch, same networks"] = PlainSAC(cfg, first_actor, first_critic, target_entropy).step
    variants["plain torch, products in bfloat16"] = PlainSAC(
        cfg, first_actor, first_critic, target_entropy, torch.bfloat16
    ).step
    blocks = {name: [] for name in variants}
    phases = {name: [] for name in variants}
    for step in variants.values():  # warm-up
        for _ in range(3):
            step(batch.clone(), {})
    for _ in range(args.repeats):
        for name, step in variants.items():
            clock: dict[str, float] = {}
            start = time.perf_counter()
            for _ in range(args.steps):
                step(batch.clone(), clock)
            blocks[name].append((time.perf_counter() - start) / args.steps)
            phases[name].append({key: value / args.steps for key, value in clock.items()})

    hidden = "x".join(str(h) for h in cfg.network.hidden_sizes)
    print(
        f"# one SAC gradient step, {hidden} networks, batch {cfg.optim.batch_size}, "
        f"{cfg.loss.num_qvalue_nets} critics, preset={args.preset or '(none: Table A.1)'}"
    )
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}, "
        f"load average {os.getloadavg()[0]:.2f}; median of {args.repeats} blocks of {args.steps} steps\n"
    )
    print("| step | total | loss forward | backward | Adam | target update | vs plain torch |")
    print("|---|---|---|---|---|---|---|")
    plain = statistics.median(blocks["plain torch, same networks"])
    for name in variants:
        total = statistics.median(blocks[name])
        cells = [
            f"{1e3 * statistics.median(p[key] for p in phases[name]):.2f} ms"
            for key in ("forward", "backward", "adam", "target")
        ]
        print(f"| {name} | {1e3 * total:.2f} ms | {' | '.join(cells)} | {total / plain:.2f}x |")

    step = next(iter(variants.values()))
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(max(args.steps // 4, 2)):
            step(batch.clone(), {})
    print("\ntorch.profiler, the TorchRL step (self CPU time, top operators):\n")
    print("```")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=40))
    print("```")


if __name__ == "__main__":
    main()
