"""The bridge server: ``n_envs`` copies of one environment in one process, frames on stdin/stdout.

stdout is reserved for frames: at start the real fd 1 is duplicated for the protocol and fd 1 is pointed at
stderr, so a stray ``print`` (or a C library writing to stdout) cannot corrupt the stream.
"""

import argparse
import json
import os
import struct
import sys
import traceback

from marie_bridge import PROTOCOL_VERSION, protocol

# Copies one process may serve; a limit so that a typo cannot start thousands of simulators.
MAX_ENVS = 4096


def hello(adapter, adapter_name, name, n_envs):
    import numpy as np

    h = dict(adapter.extra_hello)
    h.update({
        "protocol": PROTOCOL_VERSION,
        "adapter": adapter_name,
        "name": name,
        "n_envs": int(n_envs),
        "n_agents": int(adapter.n_agents),
        "obs_dim": int(adapter.obs_dim),
        "state_dim": int(adapter.state_dim),
        "sends_state": bool(adapter.send_state),
        "sends_avail": bool(adapter.sends_avail),
        "n_actions": int(adapter.n_actions),
        "action_dims": int(adapter.action_dims),
        "episode_limit": int(adapter.episode_limit),
        "action_space": adapter.action_space,
        "agents": [str(a) for a in adapter.agents],
        "obs_dims": [int(d) for d in adapter.obs_dims],
        "agent_action_dims": [int(d) for d in adapter.agent_action_dims],
        "python": sys.version.split()[0],
        "numpy": np.__version__,
    })
    h.update(getattr(adapter, "hello_override", {}))  # only the test adapter's lying modes set this
    return h


class EnvFailure(Exception):
    """An exception raised by environment copy ``env``; reported with that index."""

    def __init__(self, env, exc):
        super().__init__(str(exc))
        self.env = env
        self.exc = exc


def error_payload(exc, kind=None):
    from marie_bridge.adapters import MissingPackage

    env = None
    if isinstance(exc, EnvFailure):
        env, exc = exc.env, exc.exc
    d = {
        "kind": kind or type(exc).__name__,
        "message": str(exc),
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
        "env": env,
    }
    if isinstance(exc, MissingPackage):
        d["kind"] = "MissingPackage"
        d["module"] = exc.module
        d["pip_command"] = exc.pip_command
    return json.dumps(d).encode()


class Reply:
    """One preallocated reply frame: header, ``u32 count``, then a fixed-size slot per named copy, each an
    optional head (STEP_RESULTS) and an OBSERVATION block. Slot j's obs/state/avail are numpy views into the
    buffer, so a copy's result is written in place and the whole frame goes out with one ``write``."""

    def __init__(self, np, kind, adapter, n_envs, head_bytes):
        n, o, s = adapter.n_agents, adapter.obs_dim, adapter.sent_state_dim()
        a = adapter.n_actions if adapter.sends_avail else 0
        self.ndarray, self.asarray = np.ndarray, np.asarray
        self.kind = kind
        self.head_bytes = head_bytes
        self.slot_bytes = head_bytes + 4 * n * o + 4 * s + n * a
        self.buf = bytearray(protocol.HEADER_SIZE + 4 + n_envs * self.slot_bytes)
        self.view = memoryview(self.buf)
        self.slots = []
        for j in range(n_envs):
            at = protocol.HEADER_SIZE + 4 + j * self.slot_bytes
            obs = np.frombuffer(self.buf, "<f4", n * o, at + head_bytes).reshape(n, o)
            state = np.frombuffer(self.buf, "<f4", s, at + head_bytes + 4 * n * o)
            avail = np.frombuffer(self.buf, np.uint8, n * a, at + head_bytes + 4 * (n * o + s)).reshape(n, a)
            self.slots.append((at, obs, state if s else None, avail if a else None))

    def _put(self, view, values, what):
        """Copies one array of the adapter's result into its slot (cast to the wire type), size checked:
        numpy would otherwise broadcast a wrong-sized array silently."""
        if type(values) is not self.ndarray:
            values = self.asarray(values)
        if values.size != view.size:
            raise ValueError(f"adapter returned {what} of {values.size} values, handshake promised {view.size}")
        view[...] = values.reshape(view.shape)

    def fill(self, j, obs, state, avail):
        _, o, s, a = self.slots[j]
        put = self._put
        put(o, obs, "an observation")
        if s is not None:
            put(s, state, "a state")
        if a is not None:
            put(a, avail, "an avail mask")

    def send(self, out, count):
        length = 4 + count * self.slot_bytes
        protocol.HEADER.pack_into(self.buf, 0, protocol.MAGIC, PROTOCOL_VERSION, self.kind, length)
        protocol.COUNT.pack_into(self.buf, protocol.HEADER_SIZE, count)
        protocol.write_all(out, self.view[: protocol.HEADER_SIZE + length])


class Server:
    def __init__(self, adapters, inp, out):
        import numpy as np

        self.np = np
        self.envs = adapters
        a = adapters[0]
        self.n_actions = a.n_actions
        self.n_tokens = a.n_agents * a.action_dims
        self.observations = Reply(np, protocol.OBSERVATIONS, a, len(adapters), 0)
        self.results = Reply(np, protocol.STEP_RESULTS, a, len(adapters), protocol.STEP_HEAD.size)
        self.inp = inp
        self.out = out

    def _targets(self, payload, what, body_bytes):
        """Parses ``u32 count | u32 env[count]`` and checks the body that follows has ``count * body_bytes``."""
        if len(payload) < 4:
            raise protocol.ProtocolError(f"{what} payload of {len(payload)} bytes has no env count")
        (count,) = protocol.COUNT.unpack_from(payload)
        if not 1 <= count <= len(self.envs):
            raise protocol.ProtocolError(f"{what} for {count} envs; this process serves {len(self.envs)}")
        want = 4 + 4 * count + count * body_bytes
        if len(payload) != want:
            raise protocol.ProtocolError(f"{what} payload of {len(payload)} bytes, expected {want} for {count} envs")
        envs = list(struct.unpack_from(f"<{count}I", payload, 4))
        if max(envs) >= len(self.envs) or len(set(envs)) != count:
            raise protocol.ProtocolError(
                f"{what} names envs {envs}: each must be distinct and below {len(self.envs)}")
        return envs, 4 + 4 * count

    def reset(self, payload):
        np = self.np
        envs, at = self._targets(payload, "RESET", 8)
        seeds = np.frombuffer(payload, dtype="<u8", count=len(envs), offset=at).tolist()
        reply = self.observations
        for j, (e, seed) in enumerate(zip(envs, seeds)):
            try:
                reply.fill(j, *self.envs[e].reset(seed))
            except Exception as exc:
                raise EnvFailure(e, exc) from exc
        reply.send(self.out, len(envs))

    def step(self, payload):
        np = self.np
        envs, at = self._targets(payload, "STEP", 4 * self.n_tokens)
        tokens = np.frombuffer(payload, dtype="<u4", offset=at).reshape(len(envs), self.n_tokens)
        if tokens.size and int(tokens.max()) >= self.n_actions:
            raise protocol.ProtocolError(f"action token {int(tokens.max())} >= {self.n_actions}")
        actions = self.envs[0].decode(tokens)  # every copy's at once: copies share one action space
        reply = self.results
        buf, slots, fill = reply.buf, reply.slots, reply.fill
        pack_head = protocol.STEP_HEAD.pack_into
        for j, e in enumerate(envs):
            try:
                rew, term, trunc, won, da, de, obs, state, avail = self.envs[e].step(actions[j])
                flags = (1 if term else 0) | (2 if trunc else 0) | (4 if won else 0)
                pack_head(buf, slots[j][0], float(rew), flags, int(da), int(de))
                fill(j, obs, state, avail)
            except Exception as exc:
                raise EnvFailure(e, exc) from exc
        reply.send(self.out, len(envs))

    def serve(self):
        while True:
            try:
                frame = protocol.read_frame(self.inp)
            except protocol.ProtocolError as e:
                protocol.write_frame(self.out, protocol.ERROR, error_payload(e, "ProtocolError"))
                return 2
            if frame is None:  # parent closed stdin
                return 0
            kind, payload = frame
            try:
                if kind == protocol.STEP:
                    self.step(payload)
                elif kind == protocol.RESET:
                    self.reset(payload)
                elif kind == protocol.CLOSE:
                    for ad in self.envs:
                        ad.close()
                    return 0
                else:
                    raise protocol.ProtocolError(f"unknown frame type 0x{kind:02x}")
            except Exception as e:  # reported to Rust with its traceback; the process keeps serving
                protocol.write_frame(self.out, protocol.ERROR, error_payload(e))


def main(argv):
    p = argparse.ArgumentParser(prog="python -m marie_bridge", description=__doc__)
    p.add_argument("--adapter", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--arg", action="append", default=[], help="k=v, repeatable")
    p.add_argument("--envs", type=int, default=1, help="copies of the environment this process serves")
    p.add_argument("--protocol", type=int, default=PROTOCOL_VERSION)
    p.add_argument("--no-state", action="store_true",
                   help="leave the global state out of observation blocks (HELLO says sends_state false)")
    opts = p.parse_args(argv)

    # Keep the real stdout for frames only; everything else that writes to fd 1 lands on stderr.
    out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inp = os.fdopen(os.dup(0), "rb", buffering=1 << 16)

    if opts.protocol != PROTOCOL_VERSION:
        e = RuntimeError(f"marie-gpu speaks bridge protocol {opts.protocol}, this marie_bridge speaks "
                         f"{PROTOCOL_VERSION}: use the python/ folder of the same marie checkout")
        protocol.write_frame(out, protocol.ERROR, error_payload(e, "ProtocolMismatch"))
        return 1
    try:
        if not 1 <= opts.envs <= MAX_ENVS:
            raise ValueError(f"--envs {opts.envs}: one process serves 1..={MAX_ENVS} environment copies")
        from marie_bridge.adapters import make, parse_args

        adapters = []
        for e in range(opts.envs):
            try:
                adapters.append(make(opts.adapter, opts.name, parse_args(opts.arg)))
                adapters[-1].raw_out = out
                if opts.no_state:
                    adapters[-1].omit_state()
                h = hello(adapters[-1], opts.adapter, opts.name, opts.envs)
                if e > 0 and h != first:
                    raise ValueError(f"copy {e} of the environment has a different handshake than copy 0: "
                                     f"{json.dumps(h)} vs {json.dumps(first)}")
            except Exception as exc:
                if e == 0:
                    raise
                raise EnvFailure(e, exc) from exc
            if e == 0:
                first = h
        h = json.dumps(first).encode()
    except BaseException as e:  # noqa: BLE001 - everything goes back to Rust
        protocol.write_frame(out, protocol.ERROR, error_payload(e))
        return 1
    protocol.write_frame(out, protocol.HELLO, h)
    return Server(adapters, inp, out).serve()
