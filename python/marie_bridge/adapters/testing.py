"""``python:test:<mode>`` — a tiny deterministic env (numpy only) used by the Rust tests of the bridge's
protocol and error paths. Modes:

  counter        2 agents, obs_dim 3, state_dim 4, 5 discrete actions; obs = (seed, t, last action);
                 action 4 is unavailable on odd steps; terminates after ``limit`` steps (default 10)
  box            2 agents with Box(-2, 3, (2,)) actions, binned (``bins`` arg); obs = the decoded continuous
                 action the env received
  raise_on_init  raises in the constructor
  raise_on_step  raises ValueError from step ``at`` (1) on; with ``seed=S`` only in an episode reset with seed S
                 (so that one copy of a batch fails)
  wrong_envs     counter, but its handshake claims 99 envs (a server that lies about what it serves)
  wrong_state    counter, but its handshake's sends_state says the opposite of what was asked for
  wrong_avail    counter (discrete, masks vary), but its handshake says sends_avail false
  wrong_avail_box  box (masks not sent), but its handshake says sends_avail true
  missing        imports a module that does not exist (missing-package path)
  hang_on_step   sleeps forever on step             die_on_step    exits the process (code 3) on step
  garbage        answers a step with bytes that are no frame
  oversized      answers a step with a header announcing a 3 GiB frame
  wrong_size     answers a step with a STEP_RESULTS frame of the wrong length
  chatty         prints to stdout on every step (must not corrupt the protocol)
  nan_reward     counter, but the reward of step ``at`` (default 3) is NaN
  inf_obs        counter, but observation value [1, 2] of step ``at`` (default 3) is +inf
  nan_reset      counter, but the reset observation holds a NaN
  hang_on_init   sleeps forever in the constructor (start-up timeout)
"""

import os
import sys
import time

import numpy as np

from marie_bridge import protocol
from marie_bridge.adapters.base import DEFAULT_BINS, Adapter, tokens_to_continuous

MODES = ("counter", "box", "raise_on_init", "raise_on_step", "missing", "hang_on_step", "die_on_step",
         "garbage", "oversized", "wrong_size", "chatty", "wrong_envs", "wrong_state",
         "wrong_avail", "wrong_avail_box", "nan_reward", "inf_obs", "nan_reset", "hang_on_init")


class TestEnv(Adapter):
    def __init__(self, mode, args):
        self.mode = mode
        self.args = args
        self.agents = ["a0", "a1"]
        self.n_agents = 2
        self.obs_dim = 3
        self.obs_dims = [3, 3]
        self.state_dim = 4
        self.limit = int(args.get("limit", 10))
        self.episode_limit = self.limit
        self.raw_out = None  # set by the server for the misbehaving modes
        if mode == "hang_on_init":
            while True:
                time.sleep(3600)
        if mode == "wrong_envs":
            self.hello_override = {"n_envs": 99}
        if mode == "wrong_state":
            self.hello_override = {"sends_state": False}
        if mode == "wrong_avail":
            self.hello_override = {"sends_avail": False}
        if mode == "wrong_avail_box":
            self.hello_override = {"sends_avail": True}
        if mode in ("box", "wrong_avail_box"):
            self.mode = mode = "box"
            self.sends_avail = False  # binned: every bin is always available
            self.bins = int(args.get("bins", DEFAULT_BINS))
            self.n_actions = self.bins
            self.action_dims = 2
            self.agent_action_dims = [2, 2]
            self.action_space = {"type": "binned_continuous", "low": [-2.0, -2.0], "high": [3.0, 3.0]}
            self.obs_dim = 2
            self.obs_dims = [2, 2]
        else:
            self.n_actions = 5
            self.action_dims = 1
            self.agent_action_dims = [1, 1]
            self.action_space = {"type": "discrete"}
        self.seed = 0
        self.t = 0

    def omit_state(self):
        super().omit_state()
        if self.mode == "wrong_state":
            self.hello_override = {"sends_state": True}

    def _avail(self):
        av = np.ones((self.n_agents, self.n_actions), dtype=np.uint8)
        if self.mode != "box" and self.t % 2 == 1:
            av[:, 4] = 0
        return av

    def _state(self):
        return np.array([self.seed % 1000, self.t, 0.5, -0.5], dtype=np.float32)

    def reset(self, seed):
        self.seed = int(seed)
        self.t = 0
        obs = np.zeros((self.n_agents, self.obs_dim), dtype=np.float32)
        if self.mode != "box":
            obs[:, 0] = self.seed % 1000
        if self.mode == "nan_reset":
            obs[0, 1] = np.nan
        return obs, self._state(), self._avail()

    def step(self, tokens):
        self.t += 1
        m = self.mode
        if (m == "raise_on_step" and self.t >= int(self.args.get("at", 1))
                and int(self.args.get("seed", self.seed)) == self.seed):
            raise ValueError(f"boom from python at step {self.t}")
        if m == "hang_on_step":
            while True:
                time.sleep(3600)
        if m == "die_on_step":
            sys.stderr.write("test adapter: exiting with code 3\n")
            sys.stderr.flush()
            os._exit(3)
        if m == "garbage":
            self.raw_out.write(b"this is not a frame, just text on the protocol stream\n" * 4)
            self.raw_out.flush()
            time.sleep(30)
        if m == "oversized":
            self.raw_out.write(protocol.header(protocol.STEP_RESULTS, 3 * 1024 * 1024 * 1024))
            self.raw_out.flush()
            time.sleep(30)
        if m == "wrong_size":
            protocol.write_frame(self.raw_out, protocol.STEP_RESULTS, protocol.COUNT.pack(1) + b"\x00" * 7)
            time.sleep(30)
        if m == "chatty":
            print(f"chatty adapter: step {self.t}, printing to stdout on purpose")
            os.write(1, b"and a raw write to fd 1\n")
        if m == "box":
            t = np.asarray(tokens).reshape(self.n_agents, 2)
            obs = tokens_to_continuous(t, [-2.0, -2.0], [3.0, 3.0], self.bins)
            return 0.0, False, self.t >= self.limit, False, 0, 0, obs, self._state(), self._avail()
        obs = np.zeros((self.n_agents, self.obs_dim), dtype=np.float32)
        obs[:, 0] = self.seed % 1000
        obs[:, 1] = self.t
        obs[:, 2] = np.asarray(tokens, dtype=np.float32)
        reward = float(np.sum(tokens)) + 0.25
        bad_step = self.t == int(self.args.get("at", 3))
        if m == "nan_reward" and bad_step:
            reward = float("nan")
        if m == "inf_obs" and bad_step:
            obs[1, 2] = np.inf
        terminated = self.t >= self.limit
        return reward, terminated, False, terminated, 0, 1, obs, self._state(), self._avail()


def make(name, args):
    if name not in MODES:
        raise ValueError(f"unknown test mode {name!r}; known: {', '.join(MODES)}")
    if name == "raise_on_init":
        raise RuntimeError("raise_on_init: the test adapter refuses to start")
    if name == "missing":
        import marie_bridge_test_missing_package  # noqa: F401
    return TestEnv(name, args)
