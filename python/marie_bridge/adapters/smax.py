"""``python:smax:<map>`` — JaxMARL SMAX with its heuristic enemy (``HeuristicEnemySMAX``), e.g. ``3m``,
``2s3z``, ``3s_vs_5z``, ``smacv2_5_units`` (any name of ``jaxmarl.environments.smax.map_name_to_scenario``).

Actions are presented in SMAC's layout (``smac_actions=true``, the default), so that a policy trained on the
native SMAC-rules simulator or real SMAC sees the same tokens and masks:

    SMAC token   0 no-op    1 stop   2..5 move          6 + j  attack enemy j
    SMAX action  4 (stop)   4        0..3 (SMAX order)  5 + j

``n_actions = 6 + n_enemies``. A dead ally has only the no-op available; a live one never has it.
With ``smac_actions=false`` the native SMAX layout (``5 + n_enemies`` actions) is kept.

Other adapter args: ``reward`` (first|mean, default first: SMAX gives every ally the team reward),
``warmup`` (default true: jit-compile during the handshake, a few seconds);
everything else (``max_steps``, ``see_enemy_actions``, ``walls_cause_death``, ``attack_mode``,
``enemy_shoots`` ...) goes to ``HeuristicEnemySMAX``. Stepping uses ``step_env`` (no auto-reset),
so the last observation of an episode is the real one. Install: ``bash python/install.sh smax`` (~1 GB).
"""

import numpy as np

from marie_bridge.adapters.base import Adapter


class SmaxAdapter(Adapter):
    def __init__(self, name, args):
        import jax
        from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario

        self.jax = jax
        self.smac_actions = bool(args.pop("smac_actions", True))
        self.reward_mode = args.pop("reward", "first")
        warmup = bool(args.pop("warmup", True))
        scenario = map_name_to_scenario(name)
        self.env = HeuristicEnemySMAX(scenario=scenario, **args)
        self.agents = list(self.env.agents)
        self.n_agents = len(self.agents)
        self.n_enemies = int(self.env.num_enemies)
        self.obs_dim = int(self.env.obs_size)
        self.obs_dims = [self.obs_dim] * self.n_agents
        self.state_dim = int(self.env.state_size)
        self.n_moves = int(self.env.num_movement_actions)  # 5: four moves + stop
        self.native_actions = self.n_moves + self.n_enemies
        self.n_actions = (6 + self.n_enemies) if self.smac_actions else self.native_actions
        self.action_dims = 1
        self.agent_action_dims = [1] * self.n_agents
        self.action_space = {"type": "discrete"}
        self.episode_limit = int(self.env.max_steps)
        # token -> SMAX action
        if self.smac_actions:
            stop = self.n_moves - 1
            table = [stop, stop] + list(range(self.n_moves - 1)) + [self.n_moves + j for j in range(self.n_enemies)]
        else:
            table = list(range(self.native_actions))
        self.table = np.asarray(table, dtype=np.int32)
        self.extra_hello = {"n_enemies": self.n_enemies}
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step_env)
        self._avail = jax.jit(self.env.get_avail_actions)
        self.state = None
        self.key = None
        if warmup:
            # jit compiles reset and step (twice: the reset state's weak types differ) now, during the
            # handshake, instead of in the first seconds of the first episode
            self.reset(0)
            for _ in range(2):
                self.step(np.full(self.n_agents, 1, dtype=np.uint32))

    def _key(self, seed):
        jr = self.jax.random
        make_key = getattr(jr, "PRNGKey", None) or jr.key
        return jr.fold_in(make_key(seed & 0xFFFFFFFF), (seed >> 32) & 0xFFFFFFFF)

    def _pack(self, obs, state):
        o = np.stack([np.asarray(obs[a], dtype=np.float32).reshape(-1) for a in self.agents])
        s = np.asarray(obs["world_state"], dtype=np.float32).reshape(-1)
        av_native = self._avail(state)
        alive = np.asarray(state.state.unit_alive)[: self.n_agents]
        avail = np.zeros((self.n_agents, self.n_actions), dtype=np.uint8)
        for i, a in enumerate(self.agents):
            nat = np.asarray(av_native[a]).astype(np.uint8).reshape(-1)
            if not self.smac_actions:
                avail[i] = nat
            elif not alive[i]:
                avail[i, 0] = 1
            else:
                avail[i, 1] = nat[self.n_moves - 1]
                avail[i, 2:6] = nat[: self.n_moves - 1]
                avail[i, 6:] = nat[self.n_moves:]
        return o, s, avail

    def reset(self, seed):
        self.key, k = self.jax.random.split(self._key(int(seed)))
        obs, self.state = self._reset(k)
        return self._pack(obs, self.state)

    def step(self, tokens):
        acts = {a: int(self.table[int(tokens[i])]) for i, a in enumerate(self.agents)}
        self.key, k = self.jax.random.split(self.key)
        obs, self.state, rewards, dones, _ = self._step(k, self.state, acts)
        vals = [float(rewards[a]) for a in self.agents]
        reward = vals[0] if self.reward_mode == "first" else sum(vals) / len(vals)
        alive = np.asarray(self.state.state.unit_alive)
        allies_alive = int(alive[: self.n_agents].sum())
        enemies_alive = int(alive[self.n_agents:].sum())
        done = bool(dones["__all__"])
        wiped = allies_alive == 0 or enemies_alive == 0
        terminated = done and wiped
        truncated = done and not wiped
        won = enemies_alive == 0 and allies_alive > 0
        o, s, av = self._pack(obs, self.state)
        return (reward, terminated, truncated, won, self.n_agents - allies_alive,
                self.n_enemies - enemies_alive, o, s, av)


def make(name, args):
    return SmaxAdapter(name, args)
