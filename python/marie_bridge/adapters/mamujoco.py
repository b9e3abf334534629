"""``python:mamujoco:<Scenario>-<agent_conf>`` — gymnasium-robotics MaMuJoCo, e.g. ``HalfCheetah-2x3``,
``HalfCheetah-3x2``, ``Walker2d-2x3``, ``Ant-2x4``.

Each continuous action dimension becomes one token with ``bins`` (default 256, the paper's) uniform levels
over the agent's Box bounds; the adapter decodes tokens to continuous values and passes those to the env.
Adapter args: ``bins``, ``reward`` (default ``first``: every MaMuJoCo agent gets the same team reward),
``episode_limit``; everything else (``agent_obsk``, ``max_episode_steps`` ...) goes to
``mamujoco_v1.parallel_env``.

HalfCheetah 3x2 is not among gymnasium-robotics' built-in partitionings; it is defined here as three agents
of two consecutive joints each: (bthigh, bshin), (bfoot, fthigh), (fshin, ffoot), with the 6x1 graph.
"""

from marie_bridge.adapters.base import DEFAULT_BINS, ParallelEnvAdapter

OWN_ARGS = ("bins", "reward", "episode_limit")


def parse_name(name):
    if "-" not in name:
        raise ValueError(f"MaMuJoCo name must be <Scenario>-<agent_conf>, e.g. HalfCheetah-2x3, not {name!r}")
    scenario, conf = name.rsplit("-", 1)
    return scenario, conf


def custom_factorization(scenario, conf):
    if scenario == "HalfCheetah" and conf == "3x2":
        from gymnasium_robotics.envs.multiagent_mujoco.obsk import get_parts_and_edges

        parts, edges, globals_ = get_parts_and_edges("HalfCheetah", "6x1")
        joints = [p[0] for p in parts]  # bthigh, bshin, bfoot, fthigh, fshin, ffoot
        partition = [tuple(joints[0:2]), tuple(joints[2:4]), tuple(joints[4:6])]
        return {"partition": partition, "edges": edges, "globals": globals_}
    return None


def construct(name, kwargs):
    """The raw env, exactly as python/marie_bridge/replay.py builds it."""
    from gymnasium_robotics import mamujoco_v1

    scenario, conf = parse_name(name)
    fact = custom_factorization(scenario, conf)
    if fact is not None:
        return mamujoco_v1.parallel_env(scenario, conf, agent_factorization=fact, **kwargs)
    return mamujoco_v1.parallel_env(scenario, conf, **kwargs)


def make(name, args):
    own = {k: args.pop(k) for k in OWN_ARGS if k in args}
    env = construct(name, args)
    adapter = ParallelEnvAdapter(
        env,
        "mamujoco:" + name,
        bins=own.get("bins", DEFAULT_BINS),
        reward=own.get("reward", "first"),
        episode_limit=own.get("episode_limit"),
    )
    # MaMuJoCo's state() is single_agent_env.unwrapped._get_obs(); binding it once skips the wrapper chain
    # walk on every step (tests/bridge_envs.rs checks it bit for bit against env.state())
    adapter.state_fn = env.single_agent_env.unwrapped._get_obs
    # MaMuJoCo gives every agent the single-agent env's reward and flags, and ends all agents together
    adapter.shared_outcome = True
    return adapter
