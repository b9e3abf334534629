"""Steps envs in Python alone, for benches/bridge.rs to compare against the bridge.

    python -m marie_bridge.bench --adapter pettingzoo --name mpe2.simple_spread_v3 --steps 5000 --mode raw --envs 8

mode ``raw``: the raw env (``parallel_env``) with pre-drawn random actions, as a Python user would step it
(for MaMuJoCo: through MaMuJoCo's own ``step``, which the adapter's fast path skips).
mode ``adapter``: the bridge's adapter class (flattening, padding, masks, binning) without any IPC, doing
what the server does per frame: one ``decode`` for all copies, then each copy's ``step``; ``--no-state``
as the server started with ``--no-state`` (no global state computed).
``--envs M`` steps M copies in turn (what one bridge process serving M envs does); ``--steps`` counts env
steps over all copies. Resets (copy j seeded 100 * j, 100 * j + 1, ...) happen when an episode ends and are
included in the time, as in the bridge run.
Prints one JSON line: {"steps", "seconds", "us_per_step", "cpu_us_per_step"} (per env step; process CPU time).
"""

import argparse
import json
import time

import numpy as np


def adapter_loop(o, rng):
    from marie_bridge.adapters import make

    ads = [make(o.adapter, o.name, {}) for _ in range(o.envs)]
    ad = ads[0]
    table = rng.integers(0, ad.n_actions, size=(1024, o.envs, ad.n_agents * ad.action_dims)).astype(np.uint32)
    episodes = [0] * o.envs
    for j, a in enumerate(ads):
        if o.no_state:
            a.omit_state()
        a.reset(100 * j)

    def step_round(i):
        actions = ad.decode(table[i % 1024])
        for j, a in enumerate(ads):
            r = a.step(actions[j])
            if r[1] or r[2]:
                episodes[j] += 1
                a.reset(100 * j + episodes[j])

    return step_round


def raw_loop(o, rng):
    if o.adapter == "pettingzoo":
        from marie_bridge.adapters.pettingzoo import construct
    else:
        from marie_bridge.adapters.mamujoco import construct
    envs = [construct(o.name, {}) for _ in range(o.envs)]
    agents = list(envs[0].possible_agents)
    spaces = [envs[0].action_space(a) for a in agents]
    if hasattr(spaces[0], "n"):
        table = [{a: int(rng.integers(0, s.n)) for a, s in zip(agents, spaces)} for _ in range(1024)]
    else:
        table = [{a: rng.uniform(s.low, s.high).astype(np.float32) for a, s in zip(agents, spaces)}
                 for _ in range(1024)]
    episodes = [0] * o.envs
    for j, env in enumerate(envs):
        env.reset(seed=100 * j)

    def step_round(i):
        for j, env in enumerate(envs):
            _, _, terms, truncs, _ = env.step(table[i % 1024])
            if not env.agents or any(terms.values()) or any(truncs.values()):
                episodes[j] += 1
                env.reset(seed=100 * j + episodes[j])

    return step_round


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--adapter", required=True, choices=["pettingzoo", "mamujoco"])
    p.add_argument("--name", required=True)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--envs", type=int, default=1)
    p.add_argument("--mode", choices=["raw", "adapter"], default="raw")
    p.add_argument("--no-state", action="store_true", help="adapter mode: no global state")
    o = p.parse_args(argv)
    rng = np.random.default_rng(0)
    step_round = (adapter_loop if o.mode == "adapter" else raw_loop)(o, rng)
    rounds = max(1, o.steps // o.envs)
    c0 = time.process_time()
    t0 = time.perf_counter()
    for i in range(rounds):
        step_round(i)
    dt = time.perf_counter() - t0
    cpu = time.process_time() - c0
    n = rounds * o.envs
    print(json.dumps({"steps": n, "seconds": dt, "us_per_step": dt / n * 1e6, "cpu_us_per_step": cpu / n * 1e6}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
