"""marie_bridge: serve one Python multi-agent environment to marie-gpu over stdin/stdout.

Run as ``python -m marie_bridge --adapter ADAPTER --name NAME [--arg k=v ...]``.
The wire format is described in ``protocol.py`` and in ``docs/bridge.md``.
"""

PROTOCOL_VERSION = 1
__all__ = ["PROTOCOL_VERSION"]
