"""``StarCraft2Env``: oxwhirl SMAC's environment interface over marie's native simulator.

Same constructor, methods, attributes and return types as ``smac.env.StarCraft2Env``, so code written for
SMAC (EPyMARL's ``SMACWrapper``, pymarl, MAPPO's runners) runs by changing its import. Differences, all
on purpose:

- no StarCraft II: the simulator follows SMAC's rules (docs/env.md lists its deviations from the game);
- a time-out always sets ``info["episode_limit"] = True`` (SMAC sets it only with ``continuing_episode``),
  so a learner can tell a time limit from a real end;
- ``seed`` fixes every episode: episode ``k`` starts from the ``k``-th seed of a stream drawn from it;
- options that change SC2 behaviour this simulator does not have are refused at their non-default values.
"""

import secrets

import numpy as np

from . import _native

# Passed to the simulator.
_REWARD_OPTIONS = ("reward_sparse", "reward_death_value", "reward_win", "reward_scale_rate")
# SMAC options this simulator has at one value only (SMAC's default): any other value is refused.
_FIXED = {
    "step_mul": 8,
    "move_amount": 2,
    "difficulty": "7",
    "continuing_episode": False,
    "obs_all_health": True,
    "obs_own_health": True,
    "obs_last_action": False,
    "obs_pathing_grid": False,
    "obs_terrain_height": False,
    "obs_instead_of_state": False,
    "obs_timestep_number": False,
    "state_last_action": True,
    "state_timestep_number": False,
    "reward_only_positive": True,
    "reward_scale": True,
    "reward_defeat": 0,
    "heuristic_ai": False,
    "heuristic_rest": False,
}
# SMAC options with no effect on the simulation (the game client, replays, windows; reward_negative_scale
# only scales negative rewards, which reward_only_positive=True never gives).
_NO_EFFECT = ("game_version", "replay_dir", "replay_prefix", "window_size_x", "window_size_y", "debug",
              "reward_negative_scale")


def _check_options(kwargs):
    reward = {}
    for key, value in kwargs.items():
        if key in _REWARD_OPTIONS:
            reward[key] = value
        elif key in _FIXED:
            want = _FIXED[key]
            same = str(value) == want if key == "difficulty" else value == want
            if not same:
                raise ValueError(
                    f"StarCraft2Env: {key}={value!r} is not built in marie_sim's simulator, which has "
                    f"{key}={want!r} only (SMAC's default); remove the option or set it to {want!r}")
        elif key not in _NO_EFFECT:
            known = sorted([*_REWARD_OPTIONS, *_FIXED, *_NO_EFFECT, "map_name", "seed"])
            raise TypeError(f"StarCraft2Env got an unexpected keyword argument {key!r}; known: {', '.join(known)}")
    return reward


class StarCraft2Env:
    """One SMAC map (``map_names()``: the 13 SMAC maps, the SMACv2 scenarios ``protoss_5_vs_5``,
    ``terran_5_vs_5``, ``zerg_5_vs_5``). ``seed=None`` draws a seed from the OS (as SMAC does)."""

    def __init__(self, map_name="8m", seed=None, **kwargs):
        reward = _check_options(kwargs)
        self._seed = secrets.randbits(63) if seed is None else int(seed)
        self._sim = _native.VecSim(map_name, 1, self._seed, False, **reward)
        spec = self._sim.spec()
        if spec["n_enemies"] == 0:
            raise ValueError(f"StarCraft2Env: '{map_name}' is not a SMAC map; use marie_sim.pettingzoo or VecSim "
                             f"for it. SMAC maps: {', '.join(n for n in _native.map_names() if 'mpe' not in n)}")
        self.map_name = map_name
        self.n_agents = spec["n_agents"]
        self.n_enemies = spec["n_enemies"]
        self.n_actions = spec["n_actions"]
        self.episode_limit = spec["episode_limit"]
        self._obs_size = spec["obs_dim"]
        self._state_size = spec["state_dim"]
        self.battles_won = 0
        self.battles_game = 0
        self.timeouts = 0
        self.force_restarts = 0
        self._episode_count = 0
        self._episode_steps = 0
        self._running = False
        self.last_action = np.zeros((self.n_agents, self.n_actions), dtype=np.float32)
        self._obs = self._state = self._avail = None

    def _pull(self):
        self._obs = self._sim.obs()[0]
        self._state = self._sim.state()[0]
        self._avail = self._sim.avail()[0]

    def reset(self):
        """Starts an episode; returns ``(obs, state)`` as SMAC does."""
        self._sim.reset()
        self._pull()
        self._episode_steps = 0
        self._running = True
        self.last_action[:] = 0
        return self.get_obs(), self.get_state()

    def step(self, actions):
        """``actions``: one integer per agent (list, numpy array or tensor). Returns ``(reward, terminated,
        info)`` with ``info``'s ``battle_won``, ``dead_allies``, ``dead_enemies`` and, on a time-out,
        ``episode_limit``."""
        acts = [int(a) for a in actions]
        if len(acts) != self.n_agents:
            raise ValueError(f"StarCraft2Env.step: expected {self.n_agents} actions (one per agent), got {len(acts)}")
        reward, term, trunc, won, dead_allies, dead_enemies = self._sim.step(np.array([acts], dtype=np.int64))
        self._pull()
        self._episode_steps += 1
        self.last_action[:] = np.eye(self.n_actions, dtype=np.float32)[acts]
        info = {"battle_won": bool(won[0]), "dead_allies": int(dead_allies[0]),
                "dead_enemies": int(dead_enemies[0])}
        terminated = bool(term[0] or trunc[0])
        if terminated:
            self._running = False
            self._episode_count += 1
            self.battles_game += 1
            if won[0]:
                self.battles_won += 1
            if trunc[0]:
                self.timeouts += 1
                info["episode_limit"] = True
        return float(reward[0]), terminated, info

    def _check_started(self):
        if self._obs is None:
            raise RuntimeError("StarCraft2Env: call reset() before reading observations")

    def get_obs(self):
        """One float32 array per agent."""
        self._check_started()
        return [row.copy() for row in self._obs]

    def get_obs_agent(self, agent_id):
        self._check_started()
        return self._obs[agent_id].copy()

    def get_obs_size(self):
        return self._obs_size

    def get_state(self):
        """The global state (float32), ending with every agent's last action one-hot (SMAC's
        ``state_last_action``)."""
        self._check_started()
        return self._state.copy()

    def get_state_size(self):
        return self._state_size

    def get_avail_actions(self):
        """One list of 0/1 per agent."""
        self._check_started()
        return self._avail.astype(int).tolist()

    def get_avail_agent_actions(self, agent_id):
        self._check_started()
        return self._avail[agent_id].astype(int).tolist()

    def get_total_actions(self):
        return self.n_actions

    def get_env_info(self):
        return {"state_shape": self._state_size, "obs_shape": self._obs_size, "n_actions": self.n_actions,
                "n_agents": self.n_agents, "episode_limit": self.episode_limit}

    def get_stats(self):
        return {"battles_won": self.battles_won, "battles_game": self.battles_game,
                "battles_draw": self.timeouts, "win_rate": self.battles_won / max(self.battles_game, 1),
                "timeouts": self.timeouts, "restarts": self.force_restarts}

    def seed(self, seed=None):
        """Returns the seed (SMAC's ``seed()``); with an argument, first restarts the episode seeds from it."""
        if seed is not None:
            self._seed = int(seed)
            self._sim.reseed(0, self._seed)
        return self._seed

    def render(self, mode="human"):
        raise NotImplementedError(
            "StarCraft2Env.render: marie_sim draws no window; `marie-gpu render --map MAP --out replay.svg` "
            "writes an animated SVG of an episode")

    def save_replay(self):
        raise NotImplementedError("StarCraft2Env.save_replay: there is no StarCraft II replay without the game; "
                                  "`marie-gpu render` writes an SVG replay")

    def close(self):
        self._running = False
