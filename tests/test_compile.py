"""hvmp's primitives and the environment's dynamics under ``torch.compile``.

Users compile their own code around the primitives, and the trainer compiles the environment's dynamics
(``compile.env``): every path must trace into one graph (a graph break falls back to eager for the rest of
the function and, at a host sync, synchronizes a GPU) and compute what eager computes. Dynamo's ``explain``
and the ``eager``/``aot_eager`` backends generate no code, so these tests need no C++ compiler and stay fast;
one test runs inductor where a compiler exists.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict

import envs
import hvmp
from hvmp.data import load_dataset
from trainers.factory import compiler_available

Z = torch.linspace(0.0, 1.0, 50)


@pytest.fixture(scope="module")
def models():
    demos = load_dataset("angle").standardize()
    return {
        "promp": hvmp.ProMP.from_demos(demos, n_basis=8),
        "vmp": hvmp.VMP.from_demos(demos, n_basis=8),
        "prodmp": hvmp.ProDMP.from_demos(demos, n_basis=8),
    }


def _via(batch: int, shared_phase: bool = False):
    """Two via points per trajectory, every other pair far outside the demonstrations (VMP's bent-h branch);
    with ``shared_phase`` the last pair shares a phase (VMP's newest-wins gather; for ProMP and ProDMP two
    different positions at one phase are a nearly singular system, no test of accuracy)."""
    g = torch.Generator().manual_seed(0)
    z_via = torch.stack(
        [0.1 + 0.3 * torch.rand(batch, generator=g), 0.5 + 0.4 * torch.rand(batch, generator=g)], -1
    )
    if shared_phase:
        z_via[-1, 1] = z_via[-1, 0]
    y_via = (
        torch.randn(batch, 2, 2, generator=g)
        * torch.where(torch.arange(batch) % 2 == 0, 0.05, 2.0)[:, None, None]
    )
    return z_via, y_via


def _graph_breaks(fn, *args) -> list[str]:
    torch._dynamo.reset()
    explanation = torch._dynamo.explain(fn)(*args)
    torch._dynamo.reset()
    return [
        f"{r.reason.splitlines()[0]} at {r.user_stack[-1] if r.user_stack else '?'}"
        for r in explanation.break_reasons
    ]


@pytest.mark.parametrize("name", ["promp", "vmp", "prodmp"])
@pytest.mark.parametrize("batch", [1, 5, 300], ids=["B1", "B5", "B300_batch_last"])
def test_a_conditioned_mean_compiles_into_one_graph_and_equals_eager(models, name, batch):
    """condition(...).mean(z) traces without a graph break, with and without autograd, at the batch sizes of
    the dense small-batch path and above it (DENSE_MAX_BATCH), and computes the eager mean to 1e-4. Compiled,
    every batch takes the batch-last path with its unrolled factorization instead of LAPACK, so the two differ
    by float32 rounding (up to ~3e-5 here, ProDMP's system being the worst conditioned); both stay within
    1e-5 of the float64 mean, relative to its largest value."""
    model = models[name]
    z_via, y_via = _via(batch, shared_phase=name == "vmp")

    def mean(z_via, y_via):
        return model.condition(z_via, y_via).mean(Z)

    with hvmp.validation(False):
        with torch.no_grad():
            assert _graph_breaks(mean, z_via, y_via) == []
        assert _graph_breaks(mean, z_via, y_via.requires_grad_()) == []
        with torch.no_grad():
            y_via = y_via.detach()
            eager = mean(z_via, y_via)
            torch._dynamo.reset()
            compiled = torch.compile(mean, backend="aot_eager")(z_via, y_via)
            reference = (
                model.to(dtype=torch.float64).condition(z_via.double(), y_via.double()).mean(Z.double())
            )
    scale = reference.abs().max().item()
    for label, mean_f32 in (("compiled", compiled), ("eager", eager)):
        error = (mean_f32.double() - reference).abs().max().item()
        assert error <= 1e-5 * scale, f"{label}: {error:.2e} from the float64 mean (scale {scale:.2f})"
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)


def test_gradients_through_a_compiled_conditioning_equal_eager_ones(models):
    """d(mean)/d(y_via, z_via) through the compiled VMP conditioning (its backward compiled by AOTAutograd)
    equals eager autograd's to 1e-4."""
    model = models["vmp"]
    z_via, y_via = _via(4, shared_phase=True)

    def loss(z_via, y_via):
        return model.condition(z_via, y_via).mean(Z).square().sum()

    grads = {}
    torch._dynamo.reset()
    for label, fn in (("eager", loss), ("compiled", torch.compile(loss, backend="aot_eager"))):
        z, y = z_via.clone().requires_grad_(), y_via.clone().requires_grad_()
        with hvmp.validation(False):
            fn(z, y).backward()
        grads[label] = (z.grad, y.grad)
    torch._dynamo.reset()
    for compiled, eager in zip(grads["compiled"], grads["eager"]):
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("mp", ["vmp", "prodmp"])
def test_the_environment_dynamics_compile_into_one_graph(mp):
    env = envs.make_env("angle", mp=mp, phase="relu", num_envs=3, seed=0, n_basis=8)
    env.reset()
    action = env.action_spec.rand()

    def dynamics(action):
        return env._transition(env._s, action, path_metrics=True)

    with torch.no_grad():
        assert _graph_breaks(dynamics, action) == []


def _rollouts(env, steps: int):
    """``steps`` collector-style steps under fixed random actions (the partial resets of finished episodes
    included); the stacked per-step outputs."""
    g = torch.Generator().manual_seed(3)
    td, outs = env.reset(), []
    with torch.no_grad():
        for _ in range(steps):
            td["action"] = torch.rand(*env.batch_size, 4, generator=g) * 2 - 1
            out, td = env.step_and_maybe_reset(td)
            outs.append(out["next"].select("observation", "reward", "done", "success", "collision").clone())
    return torch.stack(outs)


def test_a_compiled_environment_steps_like_the_eager_one():
    """env.compile(): the same episodes, rewards and resets as the eager environment, 30 steps of 6 episodes
    (several end and restart). Float32 through a different factorization path: 1e-5."""

    def make():
        return envs.make_env("angle", mp="vmp", phase="relu", num_envs=6, seed=1, n_basis=8)

    eager = _rollouts(make(), 30)
    torch._dynamo.reset()
    compiled = _rollouts(make().compile(backend="aot_eager"), 30)
    torch._dynamo.reset()
    assert eager["done"].sum() >= 3  # resets happened
    torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(
    not compiler_available(torch.device("cpu")),
    reason="inductor needs a C++ compiler (compile.enabled=auto stays eager without one)",
)
def test_an_inductor_compiled_environment_steps_like_the_eager_one():
    """What compile.env runs in the thesis's long runs: inductor's generated code, Table A.1's N = 1."""

    def make():
        return envs.make_env("angle", mp="vmp", phase="relu", num_envs=1, seed=2, n_basis=8)

    eager = _rollouts(make(), 20)
    torch._dynamo.reset()
    compiled = _rollouts(make().compile(), 20)
    torch._dynamo.reset()
    torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)


def _stored_transitions(tmp_path, monkeypatch, enabled: str) -> TensorDict:
    """The replay buffer of a tiny run after 40 env steps (no gradient step: the acting path alone), with
    torch.compile on dynamo's ``aot_eager`` backend (no code generated) where ``compile.enabled=true``."""
    from test_train import compose_tiny

    from trainers.train import _checked_state, _Run

    monkeypatch.setattr(torch, "compile", functools.partial(REAL_COMPILE, backend="aot_eager"))
    torch._dynamo.reset()
    cfg = compose_tiny(
        **{"compile.enabled": enabled, "collector.init_random_frames": 8, "collector.total_frames": 40}
    )
    torch.manual_seed(0)
    run = _Run(cfg, tmp_path / enabled, torch.device("cpu"), _checked_state(cfg, tmp_path / enabled))
    # the acting path is what compile.env and compile.policy compile
    assert (run.train_env._dynamics is not envs.ViaPointEnv._transition) == (enabled == "true")
    assert bool(run.collector.compiled_policy) == (enabled == "true")
    for batch in run.collector:
        run.collect(batch)
    run.collector.shutdown()
    torch._dynamo.reset()
    return run.replay_buffer[:].clone()


REAL_COMPILE = torch.compile


def test_a_compiled_acting_path_stores_the_eager_transitions(tmp_path, monkeypatch):
    """compile.env and compile.policy (with compile.enabled): the replay buffer receives the transitions the
    eager collector stores (1e-5), and each batch's own, though the collector refills one tensordict
    (return_same_td): within an episode every transition starts where the previous one ended."""
    eager = _stored_transitions(tmp_path, monkeypatch, "false")
    compiled = _stored_transitions(tmp_path, monkeypatch, "true")
    assert eager.shape == compiled.shape == torch.Size([40])
    for key in ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done")):
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-5, atol=1e-5, msg=str(key))
    # two environments interleaved: rows 2t and 2t + 1 are step t of each
    obs, following, done = eager["observation"], eager["next", "observation"], eager["next", "done"][:, 0]
    for env in range(2):
        rows = torch.arange(env, 40, 2)
        continuing = ~done[rows[:-1]]
        assert continuing.sum() >= 5
        torch.testing.assert_close(obs[rows[1:]][continuing], following[rows[:-1]][continuing])
    assert not torch.equal(obs[:20], obs[20:])  # not one batch stored over and over


def test_compile_env_compiles_small_batches_only():
    """compile.env: a training environment of at most COMPILE_ENV_MAX_ROWS rows is compiled (there compiling
    pays), a larger one stays eager (there inductor's code was slower than eager torch's); nothing without
    compile.enabled."""
    from test_train import compose_tiny

    from trainers.factory import COMPILE_ENV_MAX_ROWS, compile_env, make_env

    def compiled(rows: int, enabled: str) -> bool:
        cfg = compose_tiny(**{"compile.enabled": enabled})
        env = compile_env(cfg, make_env(cfg, num_envs=rows, seed=0))
        return env._dynamics is not envs.ViaPointEnv._transition

    assert compiled(COMPILE_ENV_MAX_ROWS, "true")
    assert not compiled(COMPILE_ENV_MAX_ROWS + 1, "true")
    assert not compiled(4, "false")
