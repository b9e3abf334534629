"""marie_sim.StarCraft2Env used the way SMAC users use smac.env.StarCraft2Env."""

import numpy as np
import pytest

import marie_sim
from marie_sim import StarCraft2Env

SMAC_MAPS = [n for n in marie_sim.map_names() if "mpe" not in n]


class SMACWrapper:
    """EPyMARL's src/envs/smac_wrapper.py with its one import changed (``from smac.env import
    StarCraft2Env`` -> ``from marie_sim import StarCraft2Env``)."""

    def __init__(self, map_name, seed, **kwargs):
        self.env = StarCraft2Env(map_name=map_name, seed=seed, **kwargs)
        self.episode_limit = self.env.episode_limit

    def step(self, actions):
        rews, terminated, info = self.env.step(actions)
        obss = self.get_obs()
        truncated = False
        return obss, rews, terminated, truncated, info

    def get_obs(self):
        return self.env.get_obs()

    def get_obs_agent(self, agent_id):
        return self.env.get_obs_agent(agent_id)

    def get_obs_size(self):
        return self.env.get_obs_size()

    def get_state(self):
        return self.env.get_state()

    def get_state_size(self):
        return self.env.get_state_size()

    def get_avail_actions(self):
        return self.env.get_avail_actions()

    def get_avail_agent_actions(self, agent_id):
        return self.env.get_avail_agent_actions(agent_id)

    def get_total_actions(self):
        return self.env.get_total_actions()

    def reset(self, seed=None, options=None):
        obss, _ = self.env.reset()
        return obss, {}

    def render(self):
        self.env.render()

    def close(self):
        self.env.close()

    def seed(self, seed=None):
        self.env.seed(seed)

    def save_replay(self):
        self.env.save_replay()

    def get_env_info(self):
        return self.env.get_env_info()

    def get_stats(self):
        return self.env.get_stats()


# EPyMARL's sc2.yaml env_args (minus map_name and seed, which the wrapper takes by name).
EPYMARL_SC2_ARGS = dict(
    continuing_episode=False, difficulty="7", game_version=None, move_amount=2, obs_all_health=True,
    obs_instead_of_state=False, obs_last_action=False, obs_own_health=True, obs_pathing_grid=False,
    obs_terrain_height=False, obs_timestep_number=False, reward_death_value=10, reward_defeat=0,
    reward_negative_scale=0.5, reward_only_positive=True, reward_scale=True, reward_scale_rate=20,
    reward_sparse=False, reward_win=200, replay_dir="", replay_prefix="", state_last_action=True,
    state_timestep_number=False, step_mul=8, heuristic_ai=False, heuristic_rest=False, debug=False,
)


def epymarl_episode(env, rng):
    """EPyMARL's EpisodeRunner.run with a random controller: what it reads each step, in its order."""
    env.reset()
    env_info = env.get_env_info()
    terminated = False
    episode_return = 0.0
    t = 0
    stats = {}
    while not terminated:
        state, avail, obs = env.get_state(), env.get_avail_actions(), env.get_obs()
        assert np.asarray(state).shape == (env_info["state_shape"],)
        assert np.asarray(avail).shape == (env_info["n_agents"], env_info["n_actions"])
        assert np.asarray(obs).shape == (env_info["n_agents"], env_info["obs_shape"])
        actions = [rng.choice(np.nonzero(a)[0]) for a in avail]
        _, reward, terminated, truncated, info = env.step(actions)
        terminated = terminated or truncated
        episode_return += reward
        t += 1
        # The runner's transition flag: a time-out is not a real termination.
        real_end = terminated != info.get("episode_limit", False)
        stats.update({k: stats.get(k, 0) + info.get(k, 0) for k in set(stats) | set(info)})
    assert t <= env_info["episode_limit"]
    if info.get("episode_limit", False):
        assert t == env_info["episode_limit"] and not real_end and not info["battle_won"]
    else:
        assert real_end
    return episode_return, t, info


@pytest.mark.parametrize("map_name", ["3m", "2s3z", "MMM", "protoss_5_vs_5"])
def test_epymarl_runner_rollout(map_name):
    env = SMACWrapper(map_name=map_name, seed=7, **EPYMARL_SC2_ARGS)
    rng = np.random.default_rng(0)
    won = 0
    for _ in range(3):
        ret, t, info = epymarl_episode(env, rng)
        won += info["battle_won"]
        # Dense SMAC reward: non-negative, the episode return scaled to at most reward_scale_rate.
        assert -1e-6 <= ret <= 20 + 1e-4
    stats = env.get_stats()
    assert stats["battles_game"] == 3 and stats["battles_won"] == won
    assert stats["win_rate"] == pytest.approx(won / 3)
    env.close()


def test_smac_readme_random_agents():
    """SMAC's README random-agent loop, verbatim but for the import and a seed."""
    env = StarCraft2Env(map_name="8m", seed=3)
    env_info = env.get_env_info()
    n_actions = env_info["n_actions"]
    n_agents = env_info["n_agents"]
    n_episodes = 3
    for e in range(n_episodes):
        env.reset()
        terminated = False
        episode_reward = 0
        while not terminated:
            obs = env.get_obs()
            state = env.get_state()
            actions = []
            for agent_id in range(n_agents):
                avail_actions = env.get_avail_agent_actions(agent_id)
                avail_actions_ind = np.nonzero(avail_actions)[0]
                action = np.random.choice(avail_actions_ind)
                actions.append(action)
            reward, terminated, _ = env.step(actions)
            episode_reward += reward
        assert len(obs) == n_agents and len(state) == env.get_state_size()
        assert len(avail_actions) == n_actions
    assert env.get_stats()["battles_game"] == n_episodes
    env.close()


def test_every_map_constructs_with_consistent_sizes():
    for name in SMAC_MAPS:
        env = StarCraft2Env(map_name=name, seed=1)
        obs, state = env.reset()
        info = env.get_env_info()
        assert len(obs) == info["n_agents"] == env.n_agents
        assert all(o.shape == (info["obs_shape"],) and o.dtype == np.float32 for o in obs)
        assert state.shape == (info["state_shape"],)
        assert info["n_actions"] == 6 + env.n_enemies == env.get_total_actions()
        for i in range(env.n_agents):
            np.testing.assert_array_equal(env.get_obs_agent(i), obs[i])
            # SMAC's rules: a live agent can always stop, never no-op.
            assert env.get_avail_agent_actions(i)[:2] == [0, 1]


def trajectory(seed, steps=40):
    env = StarCraft2Env(map_name="2s3z", seed=seed)
    rng = np.random.default_rng(5)
    out = []
    env.reset()
    for _ in range(steps):
        actions = [rng.choice(np.nonzero(a)[0]) for a in env.get_avail_actions()]
        r, done, _ = env.step(actions)
        out.append((r, np.concatenate(env.get_obs()), env.get_state()))
        if done:
            env.reset()
    return out


def test_same_seed_same_episodes_and_other_seed_differs():
    a, b, c = trajectory(11), trajectory(11), trajectory(12)
    for (ra, oa, sa), (rb, ob, sb) in zip(a, b):
        assert ra == rb
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(sa, sb)
    assert any(not np.array_equal(oa, oc) for (_, oa, _), (_, oc, _) in zip(a, c))


def test_state_ends_with_last_actions_one_hot():
    env = StarCraft2Env(map_name="3m", seed=2)
    env.reset()
    actions = [1, 1, 1]
    env.step(actions)
    tail = env.get_state()[-env.n_agents * env.n_actions:].reshape(env.n_agents, env.n_actions)
    np.testing.assert_array_equal(tail, env.last_action)
    np.testing.assert_array_equal(tail.argmax(1), actions)


def test_time_out_sets_episode_limit():
    # Stopping in place for the whole episode never ends a 3m battle (the enemies hold until attacked
    # or until they walk in); either way the info keys must say which end it was.
    env = StarCraft2Env(map_name="3m", seed=4)
    env.reset()
    done, t = False, 0
    while not done:
        avail = env.get_avail_actions()
        _, done, info = env.step([1 if a[1] else 0 for a in avail])
        t += 1
    assert info.get("episode_limit", False) == (t == env.episode_limit)
    assert env.get_stats()["timeouts"] == int(info.get("episode_limit", False))


def test_bad_input_errors_name_the_problem():
    with pytest.raises(ValueError, match="step_mul=4"):
        StarCraft2Env(map_name="3m", step_mul=4)
    with pytest.raises(TypeError, match="obs_colour"):
        StarCraft2Env(map_name="3m", obs_colour=True)
    with pytest.raises(ValueError, match="unknown environment 'nope'"):
        StarCraft2Env(map_name="nope")
    env = StarCraft2Env(map_name="3m", seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.get_obs()
    env.reset()
    with pytest.raises(ValueError, match="expected 3 actions"):
        env.step([1, 1])
    with pytest.raises(ValueError, match="agent 0: action 0 is invalid"):
        env.step([0, 1, 1])  # no-op is for dead agents only
    with pytest.raises(ValueError, match="out of range"):
        env.step([-1, 1, 1])
