"""Replays a recorded action sequence directly on the raw Python env (no bridge, no adapter class) and
writes what the env returned, one JSON object per line, for the Rust tests to compare step by step.

    python -m marie_bridge.replay --adapter pettingzoo --name mpe2.simple_spread_v3 \
        --actions actions.txt --out replay.jsonl [--arg k=v ...]

actions.txt lines: ``reset SEED`` or ``step T0 T1 ...`` (tokens, agent-major, ``action_dims`` per agent).
Continuous envs decode tokens here with their own copy of the binning rule
(low + (high - low) * k / (bins - 1), float64, rounded once to float32).
Output lines: {"kind": "reset"|"step", "obs": [[per agent, unpadded]], "state": [...],
"reward": team reward (mean over agents; MaMuJoCo: agent 0's), "terminated": bool, "truncated": bool}.
"""

import argparse
import json

import numpy as np


def team_reward(adapter, rewards):
    vals = [float(r) for r in rewards.values()]
    if adapter == "mamujoco":
        return vals[0]
    return sum(vals) / len(vals)


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--adapter", required=True, choices=["pettingzoo", "mamujoco"])
    p.add_argument("--name", required=True)
    p.add_argument("--arg", action="append", default=[])
    p.add_argument("--actions", required=True)
    p.add_argument("--out", required=True)
    o = p.parse_args(argv)

    from marie_bridge.adapters import parse_args

    kwargs = parse_args(o.arg)
    bins = int(kwargs.pop("bins", 256))
    kwargs.pop("reward", None)
    kwargs.pop("episode_limit", None)
    if o.adapter == "pettingzoo":
        from marie_bridge.adapters.pettingzoo import construct
    else:
        from marie_bridge.adapters.mamujoco import construct
    env = construct(o.name, kwargs)
    agents = list(env.possible_agents)

    def flat(x):
        return [float(v) for v in np.asarray(x, dtype=np.float32).reshape(-1)]

    def record(kind, obs, reward=0.0, term=False, trunc=False):
        return json.dumps({
            "kind": kind,
            "obs": [flat(obs[a]) if a in obs else [] for a in agents],
            "state": flat(env.state()),
            "reward": reward,
            "terminated": term,
            "truncated": trunc,
        })

    with open(o.actions) as f, open(o.out, "w") as out:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "reset":
                obs, _ = env.reset(seed=int(parts[1]))
                out.write(record("reset", obs) + "\n")
                continue
            tokens = [int(t) for t in parts[1:]]
            acts = {}
            per = len(tokens) // len(agents)
            for i, a in enumerate(agents):
                if a not in env.agents:
                    continue
                space = env.action_space(a)
                mine = tokens[i * per:(i + 1) * per]
                if hasattr(space, "n"):
                    acts[a] = mine[0]
                else:
                    d = int(np.prod(space.shape))
                    k = np.asarray(mine[:d], dtype=np.float64)
                    lo = np.asarray(space.low, dtype=np.float64).reshape(-1)
                    hi = np.asarray(space.high, dtype=np.float64).reshape(-1)
                    acts[a] = (lo + (hi - lo) * (k / (bins - 1))).astype(np.float32).reshape(space.shape)
            obs, rewards, terms, truncs, _ = env.step(acts)
            live = [a for a in env.agents if not (terms.get(a) or truncs.get(a))]
            term = bool(any(terms.values())) and not live
            trunc = (not live) and not term
            out.write(record("step", obs, team_reward(o.adapter, rewards), term, trunc) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
