"""The primitives on CUDA: the same numbers as on the CPU, with dtype and device preserved.

Skipped where no CUDA device exists (CI, the developers' machines); run them on a GPU machine with
``pytest -m gpu``.
"""

import pytest
import torch

import hvmp
from hvmp import VMP, ProMP, make_phase, validation
from hvmp.phase import PHASES

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

CUDA = torch.device("cuda")
F64 = torch.float64
#: cpu vs cuda: the same float64 algebra in another summation order / cuSOLVER vs LAPACK; float32 keeps ~6
#: digits through the solve (residuals of order one)
TOL = {torch.float32: 1e-4, F64: 1e-9}
DTYPES = [torch.float32, F64]


def assert_same(cuda_result, cpu_result, dtype):
    assert cuda_result.device.type == "cuda" and cuda_result.dtype == cpu_result.dtype
    torch.testing.assert_close(cuda_result.cpu(), cpu_result, atol=TOL[dtype], rtol=TOL[dtype])


def via_points(batch, dtype, generator):
    u = torch.rand(batch, 2, dtype=F64, generator=generator)
    z_via = torch.stack([0.05 + 0.4 * u[:, 0], 0.55 + 0.4 * u[:, 1]], -1)  # well apart
    return z_via.to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", sorted(PHASES))
def test_phase(name, dtype):
    phase = make_phase(name)
    t = torch.linspace(-0.2, 2.0, 50, dtype=dtype)
    alpha = torch.linspace(0.5, 5.0, 50, dtype=dtype)
    for method in ("phase", "rate"):
        cpu = getattr(phase, method)(t, 0.1, alpha)
        assert_same(getattr(phase, method)(t.to(CUDA), 0.1, alpha.to(CUDA)), cpu, dtype)
    z = phase.phase(t, 0.1, alpha)
    assert_same(phase.offset(z.to(CUDA), t.to(CUDA), alpha.to(CUDA)), phase.offset(z, t, alpha), dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("cls", [ProMP, VMP], ids=["ProMP", "VMP"])
def test_learning_on_the_device(demos, cls, dtype):
    positions = demos.positions.to(dtype)
    cpu = cls.from_demos(positions, n_basis=10)
    cuda = cls.from_demos(positions.to(CUDA), n_basis=10)
    assert cuda.device.type == "cuda" and cuda.dtype == dtype
    z = torch.linspace(0, 1, 50, dtype=dtype)
    assert_same(cuda.mean(z.to(CUDA)), cpu.mean(z), dtype)
    assert_same(cuda.cov(z.to(CUDA)), cpu.cov(z), dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", [1, 4096])  # 4096: the environment's batched path
def test_promp_conditioning(promp, dtype, batch):
    gen = torch.Generator().manual_seed(0)
    cpu_model = promp.to(dtype=dtype)
    cuda_model = promp.to(device=CUDA, dtype=dtype)
    z_via = via_points(batch, dtype, gen)
    y_via = cpu_model.mean(z_via) + 0.3 * torch.randn(batch, 2, 2, dtype=F64, generator=gen).to(dtype)
    z = torch.linspace(0, 1, 200, dtype=dtype)
    cpu = cpu_model.condition(z_via, y_via)
    with validation(False):  # the hot-loop setting
        cuda = cuda_model.condition(z_via.to(CUDA), y_via.to(CUDA))
    assert cuda.batch_shape == (batch,)
    assert_same(cuda.mean(z.to(CUDA)), cpu.mean(z), dtype)
    assert_same(cuda.cov(z[::20].to(CUDA)), cpu.cov(z[::20]), dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_vmp_conditioning_both_branches(vmp, dtype):
    gen = torch.Generator().manual_seed(1)
    batch = 4096
    cpu_model = vmp.to(dtype=dtype)
    cuda_model = vmp.to(device=CUDA, dtype=dtype)
    z_via = via_points(batch, dtype, gen)
    std = cpu_model.cov(z_via).diagonal(dim1=-2, dim2=-1).sqrt()
    # every other element 8 standard deviations out: both branches in one batch
    scale = torch.where(torch.arange(batch) % 2 == 0, 0.3, 8.0).to(dtype)[:, None, None]
    y_via = cpu_model.mean(z_via) + scale * std
    z = torch.linspace(0, 1, 200, dtype=dtype)
    cpu = cpu_model.condition(z_via, y_via)
    with validation(False):
        cuda = cuda_model.condition(z_via.to(CUDA), y_via.to(CUDA))
    assert cuda.inside.device.type == "cuda" and cuda.inside.dtype == torch.bool
    assert torch.equal(cuda.inside.cpu(), cpu.inside)
    assert bool(cpu.inside.any()) and not bool(cpu.inside.all())
    assert_same(cuda.via_d2, cpu.via_d2, dtype)
    assert_same(cuda.mean(z.to(CUDA)), cpu.mean(z), dtype)
    assert_same(cuda.elementary(z.to(CUDA)), cpu.elementary(z), dtype)


@pytest.mark.parametrize("name", ["promp", "vmp"])
def test_sampling_stays_on_the_device(request, name):
    model = request.getfixturevalue(name).to(device=CUDA, dtype=torch.float32)
    z_via = torch.tensor([[0.3, 0.8]], device=CUDA)
    cond = model.condition(z_via, model.mean(z_via) + 0.1)
    z = torch.linspace(0, 1, 30, device=CUDA)
    a = cond.sample(8, z, generator=torch.Generator(device=CUDA).manual_seed(0))
    b = cond.sample(8, z, generator=torch.Generator(device=CUDA).manual_seed(0))
    assert a.shape == (8, 1, 30, 2) and a.device.type == "cuda" and a.dtype == torch.float32
    assert torch.equal(a, b) and bool(torch.isfinite(a).all())


def test_gradients_match(promp):
    z_test = torch.tensor([0.1, 0.5, 0.9], dtype=F64)
    z_via = torch.tensor([[0.3, 0.7]], dtype=F64)
    y_via = promp.mean(z_via) + 0.2

    def grads(model, device):
        zv, yv = z_via.to(device).requires_grad_(), y_via.to(device).requires_grad_()
        out = model.condition(zv, yv).mean(z_test.to(device)).sum()
        return torch.autograd.grad(out, (zv, yv))

    for cuda_grad, cpu_grad in zip(grads(promp.to(device=CUDA), CUDA), grads(promp, "cpu")):
        assert_same(cuda_grad, cpu_grad, F64)


def test_mahalanobis():
    gen = torch.Generator().manual_seed(2)
    a = torch.randn(1000, 2, 2, generator=gen)
    cov = a @ a.transpose(-1, -2) + 0.1 * torch.eye(2)
    y = torch.randn(1000, 2, generator=gen)
    cpu = hvmp.mahalanobis(y, torch.zeros(2), cov)
    assert_same(hvmp.mahalanobis(y.to(CUDA), torch.zeros(2, device=CUDA), cov.to(CUDA)), cpu, torch.float32)


def test_device_mix_is_an_error(promp):
    model = promp.to(device=CUDA)
    with pytest.raises(TypeError, match="z_via is on cpu but the primitive is on cuda"):
        model.condition(torch.tensor([0.5], dtype=F64), torch.zeros(1, 2, dtype=F64, device=CUDA))
    with pytest.raises(TypeError, match="z is on cpu but the primitive is on cuda"):
        model.mean(torch.tensor([0.5], dtype=F64))


# -- training on the device ---------------------------------------------------------------------------------
def _tiny_gpu_cells(*cells):
    from test_train import compose_tiny

    return [
        compose_tiny(
            seed=k,
            mp=mp,
            phase=phase,
            device="cuda",
            **{"env.device": "cuda", "collector.total_frames": 300, "eval.interval": 100},
        )
        for k, (mp, phase) in enumerate(cells)
    ]


def _assert_trained_on_cuda(run_dir):
    from trainers import checkpoint as ckpt

    state = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT)
    assert state["frames"] == 300 and state["tested"]
    assert all(torch.isfinite(value).all() for value in state["actor"].values())


@pytest.mark.parametrize("matmul_dtype", ["float32", "bfloat16"])
def test_training_a_run_on_cuda(tmp_path, matmul_dtype):
    """A few hundred steps with environment, replay buffer and update on the GPU, then the test protocol; with
    the networks' products in float32 and under bfloat16 autocast (network.matmul_dtype)."""
    from trainers.train import train

    (cfg,) = _tiny_gpu_cells(("vmp", "relu"))
    cfg.network.matmul_dtype = matmul_dtype
    if matmul_dtype == "bfloat16":
        cfg.optim.batch_size = (
            64  # at MatmulDtypeMLP's bfloat16 floor (min_rows), so the products do run in it
        )
    assert train(cfg, tmp_path / "run") is not None
    _assert_trained_on_cuda(tmp_path / "run")


def test_training_runs_stacked_on_cuda(tmp_path):
    """Two cells in one process on the GPU (one vmapped step), each tested and checkpointed as a single run."""
    from trainers.train import train_many

    cells = _tiny_gpu_cells(("vmp", "relu"), ("promp", "linear"))
    dirs = [tmp_path / "a", tmp_path / "b"]
    assert all(result is not None for result in train_many(list(zip(cells, dirs))))
    for run_dir in dirs:
        _assert_trained_on_cuda(run_dir)
