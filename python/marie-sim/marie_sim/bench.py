"""Batched stepping from Python against the same stepping from Rust, in one process and run.

    python -m marie_sim.bench [--maps 3m,8m,2s3z] [--envs 8] [--seconds 3]

Both sides step ``--envs`` copies with uniformly random available actions and reset finished copies at
once; the Rust side is ``marie_sim.rust_step_rate`` (a loop in Rust, no Python), the Python side
``VecSim.step`` with the actions drawn in numpy. Prints env steps per second (one env step = every agent
of one copy acting once) and the ratio. With JaxMARL installed, SMAX (``HeuristicEnemySMAX``, the bridge
adapter's env) steps the same number of copies under ``jax.vmap`` with random actions (not masked) too; that
column was not run where this was written (no JaxMARL there).
"""

import argparse
import time

import numpy as np

from . import VecSim, __version__, rust_step_rate


ROUNDS = 6


def python_rate(name, n_envs, seconds):
    vec = VecSim(name, n_envs, seed=0, auto_reset=True)
    _, _, avail = vec.reset()
    rng = np.random.default_rng(0)
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(16):
            actions = (rng.random(avail.shape) * avail).argmax(-1)
            avail = vec.step(actions).avail
            steps += n_envs
    return steps / (time.perf_counter() - t0)


def smax_rate(name, n_envs, seconds):
    try:
        import jax
        from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario
    except ImportError:
        return None
    try:
        scenario = map_name_to_scenario(name)
    except KeyError:
        return "no such map"  # MPE, and SMAC maps SMAX does not have
    env = HeuristicEnemySMAX(scenario=scenario)
    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    obs, state = jax.vmap(env.reset)(keys)

    @jax.jit
    def step(keys, state):
        # One compiled function for the whole step (a fresh key per copy included): a Python-level
        # `jax.vmap(lambda ...)` per call would be traced again every time and measure the tracer.
        keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
        acts = {a: jax.vmap(env.action_space(a).sample)(keys) for a in env.agents}
        _, state, _, _, _ = jax.vmap(env.step)(keys, state, acts)
        return keys, state

    # Compile: twice, since the state `reset` returns differs from the one `step` returns in weak types, so
    # the second call traces again (12-15 s each here).
    for _ in range(2):
        keys, state = step(keys, state)
    jax.block_until_ready(state)
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        keys, state = step(keys, state)
        steps += n_envs
    jax.block_until_ready(state)
    return steps / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", default="3m,8m,2s3z")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--seconds", type=float, default=3.0)
    a = p.parse_args()
    print(f"marie_sim {__version__}: {a.envs} copies, random available actions, medians of {ROUNDS} interleaved rounds over {a.seconds} s")
    print(f"{'map':<12}{'rust steps/s':>14}{'python steps/s':>16}{'python/rust':>13}{'smax steps/s':>14}")
    for name in a.maps.split(","):
        # Interleaved short rounds, medians: load from other processes hits both sides alike.
        rounds = [(rust_step_rate(name, a.envs, a.seconds / ROUNDS), python_rate(name, a.envs, a.seconds / ROUNDS))
                  for _ in range(ROUNDS)]
        rust = float(np.median([r for r, _ in rounds]))
        py = float(np.median([rate for _, rate in rounds]))
        smax = smax_rate(name, a.envs, a.seconds)
        if smax is None:
            smax_s = f"{'(no jaxmarl)':>14}"
        elif isinstance(smax, str):
            smax_s = f"{'(' + smax + ')':>14}"
        else:
            smax_s = f"{smax:>14.0f}"
        print(f"{name:<12}{rust:>14.0f}{py:>16.0f}{py / rust:>13.2f}{smax_s}")


if __name__ == "__main__":
    main()
