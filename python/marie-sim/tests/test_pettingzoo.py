"""marie_sim.pettingzoo against PettingZoo's own API test, on every native environment."""

import warnings

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
from pettingzoo.test import parallel_api_test  # noqa: E402

import marie_sim  # noqa: E402
from marie_sim.pettingzoo import parallel_env  # noqa: E402


@pytest.mark.parametrize("map_name", marie_sim.map_names())
def test_parallel_api_test(map_name):
    env = parallel_env(map_name, seed=3)
    with warnings.catch_warnings():
        # The API test reports some contract breaks only as warnings: make them failures.
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=1000)


def test_masks_are_smac_rules_and_state_matches_space():
    env = parallel_env("3s_vs_5z", seed=1)
    obs, infos = env.reset(seed=9)
    assert set(obs) == set(env.possible_agents) == set(infos)
    for a in env.agents:
        space = env.observation_space(a)
        assert space.contains(obs[a])
        assert obs[a]["action_mask"][:2].tolist() == [0, 1]  # live: no no-op, stop allowed
    assert env.state_space.contains(env.state())


def rollout(seed):
    env = parallel_env("2s3z")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(1)
    total, steps = 0.0, 0
    while env.agents:
        actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents}
        obs, rew, term, trunc, info = env.step(actions)
        total += rew["agent_0"]
        steps += 1
    return total, steps, info["agent_0"]


def test_reset_seed_fixes_the_episode():
    assert rollout(5) == rollout(5)
    assert len({rollout(s)[:2] for s in range(4)}) > 1


def test_missing_action_is_an_error():
    env = parallel_env("3m", seed=0)
    env.reset()
    with pytest.raises(ValueError, match="no action for agent_2"):
        env.step({"agent_0": 1, "agent_1": 1})
