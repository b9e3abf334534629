"""The bridge server: one environment, one process, frames on stdin/stdout.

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


def hello(adapter, adapter_name, name):
    import numpy as np

    return {
        "protocol": PROTOCOL_VERSION,
        "adapter": adapter_name,
        "name": name,
        "n_agents": int(adapter.n_agents),
        "obs_dim": int(adapter.obs_dim),
        "state_dim": int(adapter.state_dim),
        "n_actions": int(adapter.n_actions),
        "action_dims": int(adapter.action_dims),
        "episode_limit": int(adapter.episode_limit),
        "action_space": adapter.action_space,
        "agents": [str(a) for a in adapter.agents],
        "obs_dims": [int(d) for d in adapter.obs_dims],
        "agent_action_dims": [int(d) for d in adapter.agent_action_dims],
        "python": sys.version.split()[0],
        "numpy": np.__version__,
    }


def error_payload(exc, kind=None):
    from marie_bridge.adapters import MissingPackage

    d = {
        "kind": kind or type(exc).__name__,
        "message": str(exc),
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }
    if isinstance(exc, MissingPackage):
        d["kind"] = "MissingPackage"
        d["module"] = exc.module
        d["pip_command"] = exc.pip_command
    return json.dumps(d).encode()


class Server:
    def __init__(self, adapter, inp, out):
        import numpy as np

        self.np = np
        self.a = adapter
        self.inp = inp
        self.out = out
        self.n_tokens = adapter.n_agents * adapter.action_dims
        self.obs_bytes = adapter.n_agents * adapter.obs_dim * 4
        self.state_bytes = adapter.state_dim * 4
        self.avail_bytes = adapter.n_agents * adapter.n_actions
        self.last_avail_obj = None
        self.last_avail_bytes = b""

    def _block(self, obs, state, avail):
        np = self.np
        o = np.ascontiguousarray(obs, dtype="<f4").tobytes()
        s = np.ascontiguousarray(state, dtype="<f4").tobytes()
        if avail is self.last_avail_obj:  # adapters reuse one all-ones mask for binned actions
            v = self.last_avail_bytes
        else:
            v = np.ascontiguousarray(avail, dtype=np.uint8).tobytes()
            if getattr(self.a, "ones_avail", None) is avail:
                self.last_avail_obj, self.last_avail_bytes = avail, v
        if len(o) != self.obs_bytes or len(s) != self.state_bytes or len(v) != self.avail_bytes:
            raise ValueError(
                f"adapter returned obs/state/avail of {len(o)}/{len(s)}/{len(v)} bytes, "
                f"handshake promised {self.obs_bytes}/{self.state_bytes}/{self.avail_bytes}")
        return o, s, v

    def serve(self):
        np = self.np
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
                if kind == protocol.RESET:
                    if len(payload) != 8:
                        raise protocol.ProtocolError(f"RESET payload of {len(payload)} bytes, expected 8")
                    (seed,) = struct.unpack("<Q", payload)
                    o, s, v = self._block(*self.a.reset(seed))
                    protocol.write_frame(self.out, protocol.OBSERVATION, o, s, v)
                elif kind == protocol.STEP:
                    if len(payload) != 4 * self.n_tokens:
                        raise protocol.ProtocolError(
                            f"STEP payload of {len(payload)} bytes, expected {4 * self.n_tokens}")
                    tokens = np.frombuffer(payload, dtype="<u4")
                    if tokens.size and int(tokens.max()) >= self.a.n_actions:
                        raise protocol.ProtocolError(f"action token {int(tokens.max())} >= {self.a.n_actions}")
                    rew, term, trunc, won, da, de, obs, state, avail = self.a.step(tokens)
                    o, s, v = self._block(obs, state, avail)
                    flags = (1 if term else 0) | (2 if trunc else 0) | (4 if won else 0)
                    head = protocol.STEP_HEAD.pack(float(rew), flags, int(da), int(de))
                    protocol.write_frame(self.out, protocol.STEP_RESULT, head, o, s, v)
                elif kind == protocol.CLOSE:
                    self.a.close()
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
    p.add_argument("--protocol", type=int, default=PROTOCOL_VERSION)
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
        from marie_bridge.adapters import make, parse_args

        adapter = make(opts.adapter, opts.name, parse_args(opts.arg))
        adapter.raw_out = out
        h = json.dumps(hello(adapter, opts.adapter, opts.name)).encode()
    except BaseException as e:  # noqa: BLE001 - everything goes back to Rust
        protocol.write_frame(out, protocol.ERROR, error_payload(e))
        return 1
    protocol.write_frame(out, protocol.HELLO, h)
    return Server(adapter, inp, out).serve()
