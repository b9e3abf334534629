"""marie_bridge: serve Python multi-agent environments to marie-gpu over stdin/stdout.

Run as ``python -m marie_bridge --adapter ADAPTER --name NAME [--envs M] [--no-state] [--arg k=v ...]``: one
process serves ``M`` independent copies of the environment, stepped together by one frame per request;
``--no-state`` leaves the global state out of every observation block.
The wire format is described in ``protocol.py`` and in ``docs/bridge.md``.
"""

PROTOCOL_VERSION = 4
__all__ = ["PROTOCOL_VERSION"]
