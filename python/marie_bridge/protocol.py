"""Framed binary protocol between marie-gpu (Rust) and this package (version 4).

Every message is one frame: an 8-byte header followed by ``length`` payload bytes.

    offset 0: b"MB"            magic
    offset 2: u8  version      PROTOCOL_VERSION
    offset 3: u8  type         one of the constants below
    offset 4: u32 length       payload bytes, little-endian

One process serves ``n_envs`` copies of the environment (the handshake says how many). Requests name the
copies they address; replies carry one block per named copy, in the request's order.
Started with ``--no-state`` (Rust does not use the global state), the process says ``"sends_state": false``
in HELLO and OBSERVATION blocks leave the state out (version 3; version 2 always sent it).
An env whose every action is always available (binned continuous actions) says ``"sends_avail": false``
and OBSERVATION blocks leave the avail mask out; Rust fills all ones (version 4; version 3 always sent it).

Rust -> Python:
    RESET  u32 count | u32 env[count] | u64 seed[count]
    STEP   u32 count | u32 env[count] | u32 tokens[count * n_agents * action_dims]
    CLOSE  empty
Python -> Rust:
    HELLO         UTF-8 JSON: protocol version, n_envs and sizes (see server.hello())
    OBSERVATIONS  u32 count | count x OBSERVATION block
    STEP_RESULTS  u32 count | count x (STEP head | OBSERVATION block)
    ERROR         UTF-8 JSON: {"kind", "message", "traceback", "env" (index or null), "module"?, "pip_command"?}
OBSERVATION block: obs f32[n_agents*obs_dim] | state f32[state_dim, only if sends_state]
                   | avail u8[n_agents*n_actions, only if sends_avail]
STEP head (16 bytes): reward f32 | flags u8 (1 terminated, 2 truncated, 4 won) | 3 zero bytes
                      | dead_allies u32 | dead_enemies u32
All numbers are little-endian; f32 arrays are raw IEEE-754 bytes.
"""

import struct

from marie_bridge import PROTOCOL_VERSION

MAGIC = b"MB"
HEADER = struct.Struct("<2sBBI")
HEADER_SIZE = HEADER.size  # 8
COUNT = struct.Struct("<I")

RESET = 0x01
STEP = 0x02
CLOSE = 0x03
HELLO = 0x10
OBSERVATIONS = 0x11
STEP_RESULTS = 0x12
ERROR = 0x1F

STEP_HEAD = struct.Struct("<fB3xII")  # 16 bytes

# Largest frame this side accepts from Rust (Rust's own limit is configurable).
MAX_INCOMING = 16 * 1024 * 1024


class ProtocolError(Exception):
    pass


def header(kind: int, length: int) -> bytes:
    return HEADER.pack(MAGIC, PROTOCOL_VERSION, kind, length)


def read_exact(stream, n: int) -> bytes:
    data = stream.read(n)
    if data is None:
        data = b""
    while len(data) < n:
        more = stream.read(n - len(data))
        if not more:
            break
        data += more
    return data


def read_frame(stream):
    """Returns (type, payload), or None on a clean EOF before a header."""
    head = read_exact(stream, HEADER_SIZE)
    if not head:
        return None
    if len(head) != HEADER_SIZE:
        raise ProtocolError(f"truncated frame header ({len(head)} of {HEADER_SIZE} bytes)")
    magic, version, kind, length = HEADER.unpack(head)
    if magic != MAGIC:
        raise ProtocolError(f"bad frame magic {magic!r}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version}, this side speaks {PROTOCOL_VERSION}")
    if length > MAX_INCOMING:
        raise ProtocolError(f"frame of {length} bytes exceeds the limit of {MAX_INCOMING}")
    payload = read_exact(stream, length)
    if len(payload) != length:
        raise ProtocolError(f"truncated frame payload ({len(payload)} of {length} bytes)")
    return kind, payload


def write_all(stream, data) -> None:
    """One write call (``stream`` is unbuffered); loops only if the pipe takes ``data`` in pieces."""
    data = memoryview(data)
    while data:
        data = data[stream.write(data):]


def write_frame(stream, kind: int, payload: bytes) -> None:
    """One frame in one write call."""
    write_all(stream, header(kind, len(payload)) + payload)
