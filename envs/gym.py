"""A gymnasium view of the via-point task: one episode at a time, for stable-baselines3 and similar libraries.

The view owns a :class:`~envs.viapoint.ViaPointEnv` with a batch of one and drives it through its public TorchRL
interface (``reset``, ``step``): the task is the same code, only the calling convention differs. Registered as ``"hvmp/ViaPoint-v0"`` when :mod:`envs` is imported
(``gymnasium.make("envs:hvmp/ViaPoint-v0")`` imports it first):

>>> import gymnasium, envs
>>> env = gymnasium.make("hvmp/ViaPoint-v0", dataset="angle", mp="vmp", phase="relu")
>>> obs, info = env.reset(seed=0)
>>> obs.shape
(10,)
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from envs.viapoint import OBSERVATION_LAYOUT, make_env

__all__ = ["ENV_ID", "ViaPointGymEnv", "register"]

#: the gymnasium id of :class:`ViaPointGymEnv`
ENV_ID = "hvmp/ViaPoint-v0"


class ViaPointGymEnv(gymnasium.Env):
    """The via-point task as a ``gymnasium.Env`` over a single episode.

    Takes the keywords of :func:`envs.make_env` except ``num_envs`` (always one). Observations are float32
    ``(10,)`` arrays laid out as :data:`envs.viapoint.OBSERVATION_LAYOUT`, actions float32 ``(4,)`` in [-1, 1].
    ``info`` holds the unweighted reward terms (``r_sim``, ``r_col``, ``r_goal``, ``r_speed`` and any registered
    ones: ``self.env.term_keys``), ``success``, ``collision``, ``n_via`` and ``dt``, as in the TorchRL
    environment.

    Parameters
    ----------
    dataset, mp, phase, device, seed, n_basis, **overrides
        As in :func:`envs.make_env`. ``seed`` seeds the first episode; ``reset(seed=...)`` reseeds.
    render_mode : {None, "rgb_array"}
        gymnasium's: ``"rgb_array"`` makes :meth:`render` return the current state as drawn by
        :meth:`envs.ViaPointEnv.render`, an ``(H, W, 3)`` uint8 array.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        dataset="angle",
        mp="vmp",
        phase="relu",
        device="cpu",
        seed: int | None = None,
        n_basis: int = 20,
        render_mode: str | None = None,
        **overrides,
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if "num_envs" in overrides:
            raise ValueError(
                "ViaPointGymEnv runs one episode at a time; use envs.make_env(num_envs=N) for batches"
            )
        self.env = make_env(
            dataset, mp, phase, num_envs=1, device=device, seed=seed, n_basis=n_basis, **overrides
        )
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        # positions can leave the arena by the step that ends the episode, and times are unbounded for slow
        # speeds, so only the phase has natural bounds
        low = np.full(len(OBSERVATION_LAYOUT), -np.inf, dtype=np.float32)
        high = np.full(len(OBSERVATION_LAYOUT), np.inf, dtype=np.float32)
        low[OBSERVATION_LAYOUT.index("z")], high[OBSERVATION_LAYOUT.index("z")] = 0.0, 1.0
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        return self._numpy(self.env.reset()["observation"]), {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {action.shape}")
        td = TensorDict({"action": torch.from_numpy(action)[None]}, batch_size=[1], device=self.env.device)
        out = self.env.step(td)["next"]
        # one transfer for every scalar; .tolist() gives fresh Python numbers, never views of the state
        terms = self.env.term_keys
        keys = ("reward", *terms, "dt", "terminated", "truncated", "success", "collision", "n_via")
        values = torch.cat([out[key].reshape(1).to(torch.float64) for key in keys]).tolist()
        reward, *term_values = values[: 1 + len(terms)]
        dt, terminated, truncated, success, collision, n_via = values[1 + len(terms) :]
        info = dict(zip(terms, term_values))
        info.update(success=bool(success), collision=bool(collision), n_via=int(n_via), dt=dt)
        return self._numpy(out["observation"]), reward, bool(terminated), bool(truncated), info

    def render(self):
        """The current state as an RGB array (``render_mode="rgb_array"``), else None (gymnasium's contract)."""
        if self.render_mode != "rgb_array":
            return None
        import matplotlib.pyplot as plt
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        fig = plt.Figure(figsize=(5.0, 4.0), dpi=100)
        FigureCanvasAgg(fig)
        self.env.render(0, ax=fig.add_subplot())
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    @staticmethod
    def _numpy(observation: torch.Tensor) -> np.ndarray:
        return observation[0].cpu().numpy().copy()


def register() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point="envs.gym:ViaPointGymEnv")
