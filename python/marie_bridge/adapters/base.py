"""Adapter base classes: turn a PettingZoo-style parallel env into flat f32 arrays and action tokens."""

import numpy as np

DEFAULT_BINS = 256


def tokens_to_continuous(tokens, low, high, bins):
    """The paper's binning: token k of ``bins`` uniform levels maps to low + (high - low) * k / (bins - 1).

    Computed in float64 and rounded once to float32, so that Rust (src/env/bridge/binning.rs) gets the
    very same values. ``low``/``high`` broadcast against ``tokens``.
    """
    k = np.asarray(tokens, dtype=np.float64)
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    return (lo + (hi - lo) * (k / (bins - 1))).astype(np.float32)


def continuous_to_tokens(values, low, high, bins):
    """Nearest bin of each value, clipped to [0, bins)."""
    v = np.asarray(values, dtype=np.float64)
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    k = np.rint((v - lo) / (hi - lo) * (bins - 1))
    return np.clip(k, 0, bins - 1).astype(np.uint32)


class Adapter:
    """What the server needs from an environment.

    Attributes set by subclasses: n_agents, obs_dim, state_dim, n_actions, action_dims, episode_limit,
    action_space (dict for the handshake), agents (names), obs_dims (per agent, before padding),
    agent_action_dims (per agent, before padding).
    reset(seed) -> (obs f32[N,O], state f32[S], avail u8[N,A])
    decode(tokens u32[count, N*D]) -> ``count`` per-copy actions, in the form ``step`` takes (the server
        decodes all copies of a frame with copy 0's adapter: copies share one handshake, so one action space)
    step(actions) -> (reward, terminated, truncated, won, dead_allies, dead_enemies, obs, state, avail)
    When ``send_state`` is False (Rust asked for no state) the state may be empty and is not sent.
    ``sends_avail`` False (set by adapters whose every action is always available, e.g. binned continuous
    ones): the masks ``reset``/``step`` return are not sent; Rust fills all ones.
    """

    extra_hello = {}
    sends_avail = True
    # cleared by omit_state() when Rust says it does not use the global state (``--no-state``)
    send_state = True

    def omit_state(self):
        """Observation blocks carry obs and avail only; adapters may then skip computing the state."""
        self.send_state = False

    def decode(self, tokens):
        """Each copy's action tokens as they are (a row of ``tokens`` per copy)."""
        return tokens

    def sent_state_dim(self):
        return self.state_dim if self.send_state else 0

    def close(self):
        pass


def _flat_dim(space):
    shape = getattr(space, "shape", None)
    if shape is None:
        raise ValueError(f"cannot flatten observation space {space!r}")
    return int(np.prod(shape)) if len(shape) else 1


class ParallelEnvAdapter(Adapter):
    """Any PettingZoo ``ParallelEnv`` with Discrete or Box action spaces.

    * Observations are flattened to f32 and zero-padded to the largest per-agent observation size;
      an agent that left the episode (``env.agents`` no longer lists it) observes zeros.
    * Discrete actions: ``n_actions`` is the largest action count; the avail mask comes from an
      ``action_mask`` (in a dict observation or in the agent's info), else all ones over the agent's own
      actions. An agent that left the episode has only action 0 available (SMAC's no-op convention)
      and its token is not sent to the env.
    * Box actions: every dimension becomes one token with ``bins`` uniform levels (see tokens_to_continuous);
      ``action_dims`` is the largest per-agent dimension count, padding tokens are ignored.
    * State: ``env.state()`` if the env has one, else the concatenation of the padded observations.
    * Team reward: ``reward=mean`` (default) of the per-agent rewards, or ``sum`` or ``first``.
    """

    def __init__(self, env, name, bins=DEFAULT_BINS, reward="mean", episode_limit=None):
        import gymnasium

        self.env = env
        self.name = name
        self.agents = list(env.possible_agents)
        self.n_agents = len(self.agents)
        if reward not in ("mean", "sum", "first"):
            raise ValueError(f"reward must be mean, sum or first, not {reward!r}")
        self.reward_mode = reward
        self.bins = int(bins)

        self.obs_dims = []
        self.dict_obs = []
        for a in self.agents:
            space = env.observation_space(a)
            if isinstance(space, gymnasium.spaces.Dict) and "observation" in space.spaces:
                self.dict_obs.append(True)
                self.obs_dims.append(_flat_dim(space["observation"]))
            else:
                self.dict_obs.append(False)
                self.obs_dims.append(_flat_dim(space))
        self.obs_dim = max(self.obs_dims)

        spaces = [env.action_space(a) for a in self.agents]
        if all(isinstance(s, gymnasium.spaces.Discrete) for s in spaces):
            self.discrete = True
            self.agent_n_actions = [int(s.n) for s in spaces]
            self.n_actions = max(self.agent_n_actions)
            self.action_dims = 1
            self.agent_action_dims = [1] * self.n_agents
            self.action_space = {"type": "discrete"}
            self.default_avail = np.zeros((self.n_agents, self.n_actions), dtype=np.uint8)
            for i, n in enumerate(self.agent_n_actions):
                self.default_avail[i, :n] = 1
        elif all(isinstance(s, gymnasium.spaces.Box) for s in spaces):
            if self.bins < 2 or self.bins > 65536:
                raise ValueError(f"bins must be in 2..=65536, not {self.bins}")
            self.discrete = False
            self.n_actions = self.bins
            self.agent_action_dims = [_flat_dim(s) for s in spaces]
            self.action_dims = max(self.agent_action_dims)
            self.lows, self.highs = [], []
            for s in spaces:
                lo = np.asarray(s.low, dtype=np.float32).reshape(-1)
                hi = np.asarray(s.high, dtype=np.float32).reshape(-1)
                if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                    raise ValueError("Box action spaces must be bounded to be binned")
                pad = self.action_dims - lo.size
                self.lows.append(np.concatenate([lo, np.full(pad, -1.0, np.float32)]))
                self.highs.append(np.concatenate([hi, np.full(pad, 1.0, np.float32)]))
            # Every token's value, per agent and token position, by the one binning rule; decoding a step
            # is then one gather (bit-identical to tokens_to_continuous on the tokens themselves).
            levels = tokens_to_continuous(np.arange(self.bins)[None, None, :], np.stack(self.lows)[:, :, None],
                                          np.stack(self.highs)[:, :, None], self.bins)
            self.decode_table = levels.reshape(-1)
            self.decode_offsets = (np.arange(self.n_agents * self.action_dims) * self.bins).astype(np.int64)
            # (agent, row, own dims, shape, dtype): a float32 vector action is passed as a view
            self.box_agents = [(a, i, d, s.shape, None if (s.shape == (d,) and s.dtype == np.float32) else s.dtype)
                               for i, (a, d, s) in enumerate(zip(self.agents, self.agent_action_dims, spaces))]
            self.rows_are_actions = all(dtype is None and d == self.action_dims for _, _, d, _, dtype in self.box_agents)
            same = all(np.array_equal(self.lows[0], lo) and np.array_equal(self.highs[0], hi)
                       for lo, hi in zip(self.lows, self.highs))
            if same:
                low, high = self.lows[0], self.highs[0]
            else:  # one bound per agent and token, agent-major
                low, high = np.concatenate(self.lows), np.concatenate(self.highs)
            self.action_space = {"type": "binned_continuous",
                                 "low": [float(x) for x in low], "high": [float(x) for x in high]}
            self.default_avail = np.ones((self.n_agents, self.n_actions), dtype=np.uint8)
            self.sends_avail = False  # every bin of every dimension is always available
        else:
            raise ValueError(f"unsupported action spaces {spaces!r}: all Discrete or all Box")

        # flat observations of the padded size, masks (if any) only in infos: _pack's fast path applies
        self.plain_obs = (not any(self.dict_obs)
                          and all(d == self.obs_dim for d in self.obs_dims)
                          and all(len(env.observation_space(a).shape) == 1 for a in self.agents))
        self.has_state = hasattr(env, "state")
        # what env.state() computes; an adapter may bind it past the env's wrapper chain
        self.state_fn = getattr(env, "state", None)
        self.state_dim = self._probe_state_dim()
        self._alloc_frame()
        # every agent always shares reward, termination and truncation (set by adapters that know it)
        self.shared_outcome = False
        # env.state() is the concatenation of all agents' observations (set by adapters that know it)
        self.state_from_obs = False
        if episode_limit is None:
            episode_limit = self._find_episode_limit()
            self.enforce_limit = False
        else:
            self.enforce_limit = True
        self.episode_limit = int(episode_limit or 0)
        self.t = 0
        self.live = set(self.agents)
        self.dead = set()

    def _alloc_frame(self):
        # obs and the sent state live in one f32 buffer, reused: _pack fills both with one concatenate
        n_obs = self.n_agents * self.obs_dim
        self._frame = np.zeros(n_obs + self.sent_state_dim(), dtype=np.float32)
        self._obs_flat = self._frame[:n_obs]
        self._obs_buf = self._obs_flat.reshape(self.n_agents, self.obs_dim)
        self._state_buf = self._frame[n_obs:]

    def omit_state(self):
        super().omit_state()
        self._alloc_frame()

    # -- discovery -------------------------------------------------------------------------
    def _probe_state_dim(self):
        space = getattr(self.env, "state_space", None)
        if space is not None and getattr(space, "shape", None) is not None:
            return _flat_dim(space)
        if self.has_state:
            try:
                self.env.reset(seed=0)
                return int(np.asarray(self.env.state()).size)
            except NotImplementedError:
                self.has_state = False
        return self.n_agents * self.obs_dim

    def _find_episode_limit(self):
        for obj in (self.env, getattr(self.env, "unwrapped", None)):
            if obj is None:
                continue
            for attr in ("max_cycles", "max_steps", "episode_limit"):
                v = getattr(obj, attr, None)
                if isinstance(v, int):
                    return v
        single = getattr(self.env, "single_agent_env", None)  # MaMuJoCo
        spec = getattr(single, "spec", None)
        if spec is not None and spec.max_episode_steps:
            return spec.max_episode_steps
        return 0

    # -- conversion ------------------------------------------------------------------------
    def _pack(self, obs, infos):
        out = self._obs_buf
        if (self.plain_obs and len(obs) == self.n_agents
                and not (self.discrete and infos and any("action_mask" in i for i in infos.values()))):
            # every agent present with a flat vector of the padded size and its default mask: one numpy call
            parts = [obs[a] for a in self.agents]
            if self.send_state and self.has_state and not self.state_from_obs:
                parts.append(np.ravel(self.state_fn()))
                np.concatenate(parts, out=self._frame, casting="same_kind")
            else:
                np.concatenate(parts, out=self._obs_flat, casting="same_kind")
                if self.send_state:
                    self._state_buf[:] = self._obs_flat
            return out, self._state_buf, self.default_avail
        avail = self.default_avail if not self.discrete else np.zeros((self.n_agents, self.n_actions), dtype=np.uint8)
        for i, a in enumerate(self.agents):
            if a not in obs:
                out[i] = 0.0
                if self.discrete:
                    avail[i, 0] = 1
                continue
            o = obs[a]
            mask = None
            if self.dict_obs[i]:
                mask = o.get("action_mask")
                o = o["observation"]
            if getattr(o, "ndim", 0) != 1:
                o = np.asarray(o, dtype=np.float32).reshape(-1)
            out[i, : o.size] = o
            if self.discrete:
                if mask is None and infos is not None:
                    mask = infos.get(a, {}).get("action_mask")
                n = self.agent_n_actions[i]
                if mask is None:
                    avail[i, :n] = 1
                else:
                    avail[i, :n] = np.asarray(mask).reshape(-1)[:n] != 0
        if self.send_state:
            self._state_buf[:] = np.ravel(self.state_fn()) if self.has_state else self._obs_flat
        return out, self._state_buf, avail

    def decode(self, tokens):
        """Discrete: each copy's tokens as a list. Box: every copy's continuous values [count, N, D], by one
        gather from the table for all copies of the frame."""
        if self.discrete:
            return tokens.tolist()
        v = self.decode_table.take(self.decode_offsets + tokens)
        return v.reshape(len(tokens), self.n_agents, self.action_dims)

    def _actions(self, decoded):
        """The env's action dict from one copy's ``decode`` output (agents that left get none)."""
        live = self.live
        if self.discrete:
            return {a: t for a, t in zip(self.agents, decoded) if a in live}
        v = decoded
        if self.rows_are_actions and len(live) == self.n_agents:
            return dict(zip(self.agents, v))  # each agent's action is its row (a view)
        acts = {}
        for a, i, d, shape, dtype in self.box_agents:
            if a in live:
                acts[a] = v[i, :d] if dtype is None else v[i, :d].reshape(shape).astype(dtype, copy=False)
        return acts

    # -- the two calls ---------------------------------------------------------------------
    def reset(self, seed):
        obs, infos = self.env.reset(seed=int(seed))
        self.t = 0
        self.live = set(obs.keys())
        self.dead = set()
        return self._pack(obs, infos)

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(self._actions(actions))
        self.t += 1
        if not rewards:
            reward = 0.0
        elif self.reward_mode == "mean":
            reward = sum([float(r) for r in rewards.values()]) / len(rewards)
        elif self.reward_mode == "sum":
            reward = sum([float(r) for r in rewards.values()])
        else:
            reward = float(next(iter(rewards.values())))
        if self.shared_outcome:
            # the same outcome as below, read off one agent: all agents leave together
            a0 = self.agents[0]
            terminated = bool(terms[a0])
            truncated = bool(truncs[a0]) and not terminated
            if terminated or truncated:
                self.live = set()
            if terminated:
                self.dead.update(self.agents)
            if self.enforce_limit and self.episode_limit and self.t >= self.episode_limit and not terminated:
                truncated = True
            o, s, av = self._pack(obs, infos)
            return reward, terminated, truncated, self._won(infos), len(self.dead), 0, o, s, av
        live_agents = getattr(self.env, "agents", None)
        if live_agents is None:
            live_agents = obs
        live = {a for a in live_agents if not (terms.get(a) or truncs.get(a))}
        self.live = live
        any_term = any(terms.values())
        terminated = not live and any_term
        truncated = not live and not terminated
        if self.enforce_limit and self.episode_limit and self.t >= self.episode_limit and not terminated:
            truncated = True
        won = self._won(infos)
        if any_term:
            self.dead.update(a for a, t in terms.items() if t)
        if live and not live.issuperset(obs):
            obs = {a: obs[a] for a in obs if a in live}
        o, s, av = self._pack(obs, infos)
        return reward, terminated, truncated, won, len(self.dead), 0, o, s, av

    @staticmethod
    def _won(infos):
        for i in infos.values():
            if i.get("won", i.get("battle_won", False)):
                return True
        return False

    def close(self):
        try:
            self.env.close()
        except Exception:
            pass
