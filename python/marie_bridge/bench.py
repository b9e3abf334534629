"""Steps an env in Python alone, for benches/bridge.rs to compare against the bridge.

    python -m marie_bridge.bench --adapter pettingzoo --name mpe2.simple_spread_v3 --steps 5000 --mode raw

mode ``raw``: the raw env (``parallel_env``) with pre-drawn random actions, as a Python user would step it.
mode ``adapter``: the bridge's adapter class (flattening, padding, masks, binning) without any IPC.
Resets (seeded 0, 1, ...) happen when an episode ends and are included in the time, as in the bridge run.
Prints one JSON line: {"steps", "seconds", "us_per_step", "cpu_us_per_step"} (process CPU time).
"""

import argparse
import json
import time

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--adapter", required=True, choices=["pettingzoo", "mamujoco"])
    p.add_argument("--name", required=True)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--mode", choices=["raw", "adapter"], default="raw")
    o = p.parse_args(argv)
    rng = np.random.default_rng(0)
    if o.mode == "adapter":
        from marie_bridge.adapters import make

        ad = make(o.adapter, o.name, {})
        n = ad.n_agents * ad.action_dims
        table = rng.integers(0, ad.n_actions, size=(1024, n)).astype(np.uint32)
        ad.reset(0)
        ep = 1
        c0 = time.process_time()
        t0 = time.perf_counter()
        for i in range(o.steps):
            r = ad.step(table[i % 1024])
            if r[1] or r[2]:
                ad.reset(ep)
                ep += 1
        dt = time.perf_counter() - t0
        cpu = time.process_time() - c0
    else:
        if o.adapter == "pettingzoo":
            from marie_bridge.adapters.pettingzoo import construct
        else:
            from marie_bridge.adapters.mamujoco import construct
        env = construct(o.name, {})
        agents = list(env.possible_agents)
        spaces = [env.action_space(a) for a in agents]
        if hasattr(spaces[0], "n"):
            table = [{a: int(rng.integers(0, s.n)) for a, s in zip(agents, spaces)} for _ in range(1024)]
        else:
            table = [{a: rng.uniform(s.low, s.high).astype(np.float32) for a, s in zip(agents, spaces)}
                     for _ in range(1024)]
        env.reset(seed=0)
        ep = 1
        c0 = time.process_time()
        t0 = time.perf_counter()
        for i in range(o.steps):
            _, _, terms, truncs, _ = env.step(table[i % 1024])
            if not env.agents or any(terms.values()) or any(truncs.values()):
                env.reset(seed=ep)
                ep += 1
        dt = time.perf_counter() - t0
        cpu = time.process_time() - c0
    print(json.dumps({"steps": o.steps, "seconds": dt, "us_per_step": dt / o.steps * 1e6,
                      "cpu_us_per_step": cpu / o.steps * 1e6}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
