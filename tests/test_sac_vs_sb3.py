"""One gradient step of this trainer against stable-baselines3's SAC (a test-only dependency).

Same networks (the actor's scale mapped by ``exp`` as SB3's is), same weights, same batch, same Gaussian noise:
the actor's and entropy coefficient's gradients must agree, the critics' up to a constant factor of 2 that Adam
cancels, so that a difference in learning between the two trainers (benchmarks/bench_train.py) is not one of
their arithmetic. The one known difference of
arithmetic: SB3 scores tanh's Jacobian as ``log(1 - tanh(x)^2 + 1e-6)``, TorchRL exactly; the policy's samples
at these fresh weights and unit noise stay away from saturation, where the two agree to ~1e-6 (6e-5 relative in
the gradients, measured).

The step order is not compared: SB3 steps the critics before it evaluates the actor's loss, this trainer
evaluates all three losses at the pre-step parameters (``trainers.factory.make_update``). The test therefore
holds SB3's critics still while it records their gradients, so both actors see the same critics.
"""

import gymnasium
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor
from test_train import compose_tiny
from torch import nn

import envs
from trainers.factory import make_env, make_loss, make_sac_agent

sb3 = pytest.importorskip("stable_baselines3")

HIDDEN = [32, 32]
BATCH = 64
TARGET_ENTROPY = 0.25  # Table A.1's


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def copy_sb3_weights(model, loss) -> None:
    """SB3's actor, critics and target critics -> the SACLoss's parameters (in place)."""
    actor = model.actor
    params = loss.actor_network_params.flatten_keys()
    (first, second), (mu, log_std) = linears(actor.latent_pi), (actor.mu, actor.log_std)
    last = (
        "module.0.module.0.4"  # the MLP's output layer: [loc, scale parameter] (NormalParamExtractor's split)
    )
    with torch.no_grad():
        for name, layer in (("module.0.module.0.0", first), ("module.0.module.0.2", second)):
            params[f"{name}.weight"].copy_(layer.weight)
            params[f"{name}.bias"].copy_(layer.bias)
        params[f"{last}.weight"].copy_(torch.cat([mu.weight, log_std.weight]))
        params[f"{last}.bias"].copy_(torch.cat([mu.bias, log_std.bias]))
        for ours, theirs in (
            (loss.qvalue_network_params, model.critic),
            (loss.target_qvalue_network_params, model.critic_target),
        ):
            flat = ours.flatten_keys()
            for q, net in enumerate(theirs.q_networks):
                for name, layer in zip(("module.0", "module.2", "module.4"), linears(net)):
                    flat[f"{name}.weight"][q].copy_(layer.weight)
                    flat[f"{name}.bias"][q].copy_(layer.bias)


def sb3_gradients(model, samples) -> dict[str, list[torch.Tensor]]:
    """Gradients of one SB3 ``train`` step on ``samples``; the critics' step is recorded, not taken."""
    grads: dict[str, list[torch.Tensor]] = {}

    def recorder(name, optimizer, take_step):
        step = optimizer.step

        def record(*args, **kwargs):
            grads[name] = [p.grad.clone() for group in optimizer.param_groups for p in group["params"]]
            return step(*args, **kwargs) if take_step else None

        return record

    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))  # train() logs its losses
    model.replay_buffer.sample = lambda *args, **kwargs: samples
    model.actor.optimizer.step = recorder("actor", model.actor.optimizer, take_step=False)
    model.critic.optimizer.step = recorder("critic", model.critic.optimizer, take_step=False)
    model.ent_coef_optimizer.step = recorder("alpha", model.ent_coef_optimizer, take_step=False)
    model.train(gradient_steps=1, batch_size=BATCH)
    return grads


@pytest.fixture
def fixed_noise(monkeypatch):
    """Every ``Normal.rsample`` returns loc + scale * one fixed draw: both libraries reparameterize through it."""
    noise = torch.randn(BATCH, 4, generator=torch.Generator().manual_seed(7))

    def rsample(self, sample_shape=()):
        return self.loc + self.scale * noise.expand_as(self.loc)

    monkeypatch.setattr(torch.distributions.Normal, "rsample", rsample)


@pytest.mark.parametrize("fused_critics", [True, False])
def test_one_gradient_step_matches_stable_baselines3(fixed_noise, fused_critics):
    from stable_baselines3 import SAC
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    cfg = compose_tiny(
        **{
            "network.hidden_sizes": str(HIDDEN).replace(" ", ""),
            "env.num_envs": 1,
            "loss.target_entropy": TARGET_ENTROPY,
            "loss.fused_critics": str(fused_critics).lower(),
            "compile.enabled": "false",
        }
    )
    env = make_env(cfg, num_envs=1, seed=0)
    actor, critic = make_sac_agent(cfg, env, torch.device("cpu"))
    actor.module[0].module[1] = NormalParamExtractor(scale_mapping="exp", scale_lb=1e-8)  # SB3: std = exp(.)
    loss, _ = make_loss(cfg, actor, critic)

    torch.manual_seed(0)
    model = SAC(
        "MlpPolicy",
        gymnasium.make(envs.ENV_ID, dataset=cfg.dataset.name, mp=cfg.mp.name, phase=cfg.phase.name, seed=0),
        policy_kwargs={"net_arch": HIDDEN},
        learning_rate=cfg.optim.lr,
        batch_size=BATCH,
        gamma=cfg.loss.gamma,
        tau=cfg.loss.tau,
        ent_coef="auto_1.0",
        target_entropy=TARGET_ENTROPY,
        learning_starts=0,
        device="cpu",
    )
    copy_sb3_weights(model, loss)

    gen = torch.Generator().manual_seed(3)
    obs_dim = env.observation_spec["observation"].shape[-1]
    obs, next_obs = torch.randn(2, BATCH, obs_dim, generator=gen)
    action = torch.rand(BATCH, 4, generator=gen) * 1.8 - 0.9
    reward = torch.randn(BATCH, 1, generator=gen)
    done = torch.rand(BATCH, 1, generator=gen) < 0.2
    batch = TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {
                "observation": next_obs,
                "reward": reward,
                "done": done,
                "terminated": done,
                "dt": torch.ones(BATCH, 1),
            },
        },
        batch_size=[BATCH],
    )
    theirs = sb3_gradients(model, ReplayBufferSamples(obs, action, next_obs, done.float(), reward))

    losses = loss(batch)
    (
        losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
    ).backward()  # make_update's objective

    actor_grads = loss.actor_network_params.flatten_keys()
    last = "module.0.module.0.4"
    ours_actor = [
        actor_grads[f"module.0.module.0.{i}.{kind}"].grad for i in (0, 2) for kind in ("weight", "bias")
    ]
    # SB3's actor parameters in order: latent_pi (w, b, w, b), mu (w, b), log_std (w, b)
    ours_actor += [
        actor_grads[f"{last}.weight"].grad[:4],
        actor_grads[f"{last}.bias"].grad[:4],
        actor_grads[f"{last}.weight"].grad[4:],
        actor_grads[f"{last}.bias"].grad[4:],
    ]
    critic_grads = loss.qvalue_network_params.flatten_keys()
    ours_critic = [
        critic_grads[f"module.{i}.{kind}"].grad[q]
        for q in range(2)
        for i in (0, 2, 4)
        for kind in ("weight", "bias")
    ]
    assert len(theirs["actor"]) == len(ours_actor) and len(theirs["critic"]) == len(ours_critic)
    # TorchRL's l2 critic loss is (q - target)^2 summed over the critics, SB3's 0.5 * MSE per critic: twice the
    # gradient, which Adam's update m / sqrt(v) does not see (it is invariant to a constant gradient scale)
    critic_scale = 2.0
    for name, ours_list, theirs_list, factor in (
        ("actor", ours_actor, theirs["actor"], 1.0),
        ("critic", ours_critic, theirs["critic"], critic_scale),
        ("alpha", [loss.log_alpha.grad.reshape(1)], [g.reshape(1) for g in theirs["alpha"]], 1.0),
    ):
        for k, (a, b) in enumerate(zip(ours_list, theirs_list)):
            b = factor * b
            scale = b.abs().max()
            assert scale > 0 and (a - b).abs().max() <= 1e-3 * scale, (
                f"{name} parameter {k}: max |ours - SB3| {(a - b).abs().max():.3g}, max |SB3| {scale:.3g}"
            )
