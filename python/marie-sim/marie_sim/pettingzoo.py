"""A PettingZoo ``ParallelEnv`` over marie's native environments (``pip install marie-sim[pettingzoo]``).

Observations are dicts ``{"observation": float32 [obs_dim], "action_mask": int8 [n_actions]}``, the action
masking PettingZoo documents (its ``parallel_api_test`` samples under the mask). The team shares one reward.
SMAC agents that die stay in ``agents`` until the episode ends, with only the no-op available (SMAC's own
convention, which cooperative learners such as MAPPO and QMIX expect); the episode's end removes them all.
"""

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import _native


def parallel_env(map_name="3m", seed=0, **reward):
    """``map_name``: any of ``marie_sim.map_names()``; ``seed`` fixes every episode (``reset(seed=...)``
    restarts the episode seeds from a new one)."""
    return MarieParallelEnv(map_name, seed, **reward)


class MarieParallelEnv(ParallelEnv):
    metadata = {"name": "marie_sim_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, map_name="3m", seed=0, **reward):
        self._sim = _native.VecSim(map_name, 1, int(seed), False, **reward)
        spec = self._sim.spec()
        self.map_name = spec["name"]
        self.render_mode = None
        self.possible_agents = [f"agent_{i}" for i in range(spec["n_agents"])]
        self.agents = []
        self.n_actions = spec["n_actions"]
        self.episode_limit = spec["episode_limit"]
        self._obs_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (spec["obs_dim"],), np.float32),
            "action_mask": spaces.Box(0, 1, (spec["n_actions"],), np.int8),
        })
        self._action_space = spaces.Discrete(spec["n_actions"])
        self.state_space = spaces.Box(-np.inf, np.inf, (spec["state_dim"],), np.float32)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._action_space

    def _observations(self):
        obs, avail = self._sim.obs()[0], self._sim.avail()[0]
        return {a: {"observation": obs[i], "action_mask": avail[i]} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._sim.reseed(0, int(seed))
        self._sim.reset()
        self.agents = self.possible_agents[:]
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step called after the episode ended; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step: no action for {', '.join(missing)} (every live agent acts each step; a dead "
                             f"SMAC agent takes action 0, the no-op)")
        acts = np.array([[int(actions[a]) for a in self.possible_agents]], dtype=np.int64)
        reward, term, trunc, won, dead_allies, dead_enemies = self._sim.step(acts)
        info = {"battle_won": bool(won[0]), "dead_allies": int(dead_allies[0]), "dead_enemies": int(dead_enemies[0])}
        agents = self.agents
        obs = self._observations()
        if term[0] or trunc[0]:
            self.agents = []
        return (obs, {a: float(reward[0]) for a in agents}, {a: bool(term[0]) for a in agents},
                {a: bool(trunc[0]) for a in agents}, {a: dict(info) for a in agents})

    def state(self):
        return self._sim.state()[0]

    def render(self):
        # render_mode is always None (no render modes): PettingZoo's contract is to do nothing then.
        return None

    def close(self):
        self.agents = []
