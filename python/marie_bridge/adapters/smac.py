"""``python:smac:<map>`` — real StarCraft II through oxwhirl SMAC (``smac.env.StarCraft2Env``), e.g. ``3m``.

Needs StarCraft II and its maps installed separately (SC2PATH); without them the handshake fails with a
MissingPackage error that lists what is missing and how to install it (see docs/bridge.md). Tokens and masks are
SMAC's own (0 no-op, 1 stop, 2..5 move, 6+ attack). SMAC seeds at construction, not per reset: the seed of
the first ``reset`` creates the game; later resets with a different seed restart the game only when
``reseed=true`` is passed (slow: it relaunches SC2), otherwise they continue its random stream.
Adapter args go to ``StarCraft2Env`` (``difficulty``, ``step_mul``, ``reward_only_positive`` ...) except
``reseed``. Not tested in CI (no StarCraft II there).
"""

import os

import numpy as np

from marie_bridge.adapters.base import Adapter

SC2_DOWNLOAD = "https://github.com/Blizzard/s2client-proto#downloads"
SMAC_MAPS = "https://github.com/oxwhirl/smac/releases/download/v0.1-beta1/SMAC_Maps.zip"


def sc2_path():
    """Where pysc2 looks for StarCraft II on Linux: $SC2PATH, else ~/StarCraftII."""
    return os.path.expanduser(os.environ.get("SC2PATH") or "~/StarCraftII")


def check_installation():
    """Raises MissingPackage naming everything that is missing (StarCraft II, its SMAC maps, the smac
    package) and how to install it, before SMAC would fail somewhere inside pysc2."""
    from marie_bridge.adapters import MissingPackage, pip_fix

    problems = []
    base = sc2_path()
    where = f"SC2PATH={os.environ['SC2PATH']}" if os.environ.get("SC2PATH") else "SC2PATH is unset"
    if not os.path.isdir(os.path.join(base, "Versions")):
        problems.append(
            f"StarCraft II is not installed at {base} ({where}). Install the Linux package (SC2.4.10) from "
            f"{SC2_DOWNLOAD}, unzip it, and set SC2PATH to its StarCraftII folder")
    elif not os.path.isdir(os.path.join(base, "Maps", "SMAC_Maps")):
        problems.append(f"the SMAC maps are not in {base}/Maps/SMAC_Maps: unzip {SMAC_MAPS} into {base}/Maps/")
    pip = ""
    module = "StarCraftII"
    try:
        import smac.env  # noqa: F401
    except ModuleNotFoundError as e:
        module = e.name or "smac"
        pip, script = pip_fix("smac", "smac")
        problems.append(
            f"the Python package oxwhirl SMAC (module '{module}') is not installed in this interpreter. Fix: {pip}"
            f"  (or: {script}); note that PyPI's package called 'smac' is a different project (SMAC3)")
    if problems:
        msg = "python:smac needs StarCraft II, the SMAC maps and oxwhirl SMAC; missing here:\n  - " + \
            "\n  - ".join(problems)
        raise MissingPackage(module, "smac", pip, msg)


class SmacAdapter(Adapter):
    def __init__(self, name, args):
        from smac.env import StarCraft2Env

        self.cls = StarCraft2Env
        self.map_name = name
        self.reseed = bool(args.pop("reseed", False))
        self.kwargs = args
        self.seed = None
        self.env = StarCraft2Env(map_name=name, **args)
        info = self.env.get_env_info()
        self.n_agents = int(info["n_agents"])
        self.agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.obs_dim = int(info["obs_shape"])
        self.obs_dims = [self.obs_dim] * self.n_agents
        self.state_dim = int(info["state_shape"])
        self.n_actions = int(info["n_actions"])
        self.action_dims = 1
        self.agent_action_dims = [1] * self.n_agents
        self.action_space = {"type": "discrete"}
        self.episode_limit = int(info["episode_limit"])

    def _pack(self):
        o = np.asarray(self.env.get_obs(), dtype=np.float32).reshape(self.n_agents, self.obs_dim)
        s = np.asarray(self.env.get_state(), dtype=np.float32).reshape(-1)
        av = np.asarray(self.env.get_avail_actions(), dtype=np.uint8).reshape(self.n_agents, self.n_actions)
        return o, s, av

    def reset(self, seed):
        seed = int(seed) & 0x7FFFFFFF
        if self.seed is None or (self.reseed and seed != self.seed):
            self.env.close()
            self.env = self.cls(map_name=self.map_name, seed=seed, **self.kwargs)
            self.seed = seed
        self.env.reset()
        return self._pack()

    def step(self, tokens):
        reward, terminated, info = self.env.step([int(t) for t in tokens])
        truncated = bool(info.get("episode_limit", False))
        terminated = bool(terminated) and not truncated
        o, s, av = self._pack()
        return (float(reward), terminated, truncated, bool(info.get("battle_won", False)),
                int(info.get("dead_allies", 0)), int(info.get("dead_enemies", 0)), o, s, av)

    def close(self):
        self.env.close()


def make(name, args):
    check_installation()
    return SmacAdapter(name, args)
