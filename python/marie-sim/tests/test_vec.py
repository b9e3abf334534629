"""Batched stepping: many copies in one call agree with single copies, shapes and errors."""

import numpy as np
import pytest

from marie_sim import StarCraft2Env, VecSim


def random_actions(avail, rng):
    """One uniformly random available action per agent, vectorized over copies and agents."""
    scores = rng.random(avail.shape) * avail
    return scores.argmax(-1)


@pytest.mark.parametrize("map_name,n_envs", [("3m", 1), ("2s3z", 5), ("mpe:simple_spread", 3)])
def test_batch_matches_single_copies(map_name, n_envs):
    seeds = [101, 7, 99999, 3, 12][:n_envs]
    vec = VecSim(map_name, n_envs)
    singles = [VecSim(map_name, 1) for _ in range(n_envs)]
    for i, s in enumerate(seeds):
        vec._native.reset_copy_with(i, s)
        singles[i]._native.reset_copy_with(0, s)
    rng = np.random.default_rng(2)
    for _ in range(30):
        actions = random_actions(vec._native.avail(), rng)
        out = vec.step(actions)
        for i, env in enumerate(singles):
            one = env.step(actions[i:i + 1])
            np.testing.assert_array_equal(out.obs[i], one.obs[0])
            np.testing.assert_array_equal(out.state[i], one.state[0])
            np.testing.assert_array_equal(out.avail[i], one.avail[0])
            assert out.reward[i] == one.reward[0] and out.terminated[i] == one.terminated[0]
        if (out.terminated | out.truncated).any():
            break
    assert out.obs.shape == (n_envs, vec.n_agents, vec.obs_dim) and out.obs.dtype == np.float32
    assert out.state.shape == (n_envs, vec.state_dim)
    assert out.avail.shape == (n_envs, vec.n_agents, vec.n_actions) and out.avail.dtype == np.int8


def test_auto_reset_keeps_stepping_and_counts_episodes():
    vec = VecSim("3m", 4, seed=1, auto_reset=True)
    _, _, avail = vec.reset()
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(300):
        out = vec.step(random_actions(avail, rng))
        avail = out.avail
        ends += int((out.terminated | out.truncated).sum())
        # A finished copy already shows its next episode's first mask: every agent alive.
        for i in np.flatnonzero(out.terminated | out.truncated):
            assert (out.avail[i, :, 1] == 1).all()
    assert ends >= 4


def test_same_seed_same_batch():
    def run():
        vec = VecSim("8m", 3, seed=42, auto_reset=True)
        _, _, avail = vec.reset()
        rng = np.random.default_rng(3)
        rewards = []
        for _ in range(60):
            out = vec.step(random_actions(avail, rng))
            avail = out.avail
            rewards.append(out.reward.copy())
        return np.array(rewards), out.obs
    (r1, o1), (r2, o2) = run(), run()
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(o1, o2)
    assert r1.sum() > 0


def test_heuristic_beats_random_on_3m():
    def first_episode_wins(policy):
        vec = VecSim("3m", 8, seed=5, auto_reset=True)
        _, _, avail = vec.reset()
        rng = np.random.default_rng(0)
        ended = np.zeros(8, bool)
        won = np.zeros(8, bool)
        while not ended.all():
            out = vec.step(vec.heuristic_actions() if policy == "heuristic" else random_actions(avail, rng))
            avail = out.avail
            new = (out.terminated | out.truncated) & ~ended
            won[new] = out.won[new]
            ended |= new
        return int(won.sum())
    assert first_episode_wins("heuristic") > first_episode_wins("random")


def test_errors():
    with pytest.raises(ValueError, match="n_envs must be at least 1"):
        VecSim("3m", 0)
    with pytest.raises(ValueError, match="apply to SMAC maps only"):
        VecSim("mpe:simple_spread", 1, reward_sparse=True)
    with pytest.raises(ValueError, match="Python-bridge"):
        VecSim("python:pettingzoo:mpe2.simple_spread_v3", 1)
    vec = VecSim("3m", 2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.ones((2, 3)))
    vec.reset()
    with pytest.raises(ValueError, match=r"shape \(n_envs, n_agents\) = \(2, 3\)"):
        vec.step(np.ones((3, 3)))
    with pytest.raises(ValueError, match="env copy 1"):
        vec.step(np.array([[1, 1, 1], [1, 0, 1]]))
    with pytest.raises(ValueError, match="env copy 5 does not exist"):
        vec._native.reset_copy_with(5, 0)
    assert isinstance(StarCraft2Env, type)
