"""Batched stepping: ``n_envs`` copies of one environment per call, the GIL released while Rust steps."""

from typing import NamedTuple

import numpy as np

from . import _native


class VecStep(NamedTuple):
    """One batched step. Arrays have ``n_envs`` rows; ``obs``, ``state`` and ``avail`` are the next
    observation (with ``auto_reset``, a finished copy's first observation of its next episode)."""

    obs: np.ndarray  # float32 [n_envs, n_agents, obs_dim]
    state: np.ndarray  # float32 [n_envs, state_dim]
    avail: np.ndarray  # int8 [n_envs, n_agents, n_actions]
    reward: np.ndarray  # float32 [n_envs], the team reward
    terminated: np.ndarray  # bool [n_envs]: the episode ended by the rules
    truncated: np.ndarray  # bool [n_envs]: the episode hit its time limit
    won: np.ndarray  # bool [n_envs]
    dead_allies: np.ndarray  # uint32 [n_envs]
    dead_enemies: np.ndarray  # uint32 [n_envs]


class VecSim:
    """``n_envs`` copies of ``map_name``. Copy ``i``'s episodes draw their seeds from stream ``i`` of ``seed``,
    so a run is fixed by ``(map_name, n_envs, seed)``. SMAC reward options (``reward_sparse``,
    ``reward_death_value``, ``reward_win``, ``reward_scale_rate``) apply to SMAC maps only."""

    def __init__(self, map_name: str, n_envs: int = 1, seed: int = 0, auto_reset: bool = False, **reward):
        self._native = _native.VecSim(map_name, n_envs, seed, auto_reset, **reward)
        spec = self._native.spec()
        self.map_name = spec["name"]
        self.n_envs = n_envs
        self.n_agents = spec["n_agents"]
        self.n_enemies = spec["n_enemies"]
        self.n_actions = spec["n_actions"]
        self.obs_dim = spec["obs_dim"]
        self.state_dim = spec["state_dim"]
        self.episode_limit = spec["episode_limit"]

    def reset(self):
        """Starts a new episode in every copy; returns ``(obs, state, avail)``."""
        self._native.reset()
        return self._native.obs(), self._native.state(), self._native.avail()

    def step(self, actions) -> VecStep:
        """``actions``: integers ``[n_envs, n_agents]``, each available under the current ``avail``."""
        a = np.ascontiguousarray(actions, dtype=np.int64)
        if a.ndim == 1 and a.size == self.n_envs * self.n_agents:
            a = a.reshape(self.n_envs, self.n_agents)
        out = self._native.step(a)
        return VecStep(self._native.obs(), self._native.state(), self._native.avail(), *out)

    def heuristic_actions(self) -> np.ndarray:
        """The simulator's scripted policy for every copy (SMAC: attack the closest enemy), ``[n_envs, n_agents]``."""
        return self._native.heuristic_actions()
