"""Adapter registry. ``make(adapter, name, args)`` builds an Adapter; imports are lazy so that a missing
package only matters for the adapter that needs it, and is reported with the pip command that fixes it."""

import importlib
import os
import sys

PYTHON_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# adapter -> (module in this package, requirements file, install.sh target)
ADAPTERS = {
    "pettingzoo": ("marie_bridge.adapters.pettingzoo", "requirements-mpe.txt", "mpe"),
    "mamujoco": ("marie_bridge.adapters.mamujoco", "requirements-mamujoco.txt", "mamujoco"),
    "smax": ("marie_bridge.adapters.smax", "requirements-smax.txt", "smax"),
    "smac": ("marie_bridge.adapters.smac", "requirements-smac.txt", "smac"),
    "test": ("marie_bridge.adapters.testing", None, None),
}

# top-level modules that come from a requirements file of their own (for pettingzoo:<module>.<env>)
MODULE_REQUIREMENTS = {
    "mpe2": ("requirements-mpe.txt", "mpe"),
    "pettingzoo": ("requirements-mpe.txt", "mpe"),
    "gymnasium": ("requirements-mpe.txt", "mpe"),
    "numpy": ("requirements-mpe.txt", "mpe"),
    "scipy": ("requirements-mpe.txt", "mpe"),
    "pygame": ("requirements-mpe.txt", "mpe"),
    "gymnasium_robotics": ("requirements-mamujoco.txt", "mamujoco"),
    "mujoco": ("requirements-mamujoco.txt", "mamujoco"),
    "jax": ("requirements-smax.txt", "smax"),
    "jaxlib": ("requirements-smax.txt", "smax"),
    "jaxmarl": ("requirements-smax.txt", "smax"),
    "smac": ("requirements-smac.txt", "smac"),
    "pysc2": ("requirements-smac.txt", "smac"),
}


class MissingPackage(Exception):
    def __init__(self, module, adapter, pip_command, message):
        super().__init__(message)
        self.module = module
        self.adapter = adapter
        self.pip_command = pip_command


def pip_fix(module, adapter):
    top = (module or "").split(".")[0]
    req = MODULE_REQUIREMENTS.get(top)
    if req is None and adapter in ADAPTERS and ADAPTERS[adapter][1]:
        req = ADAPTERS[adapter][1:]
    if req is not None:
        path = os.path.join(PYTHON_DIR, req[0])
        return f"{sys.executable} -m pip install -r {path}", f"bash python/install.sh {req[1]}"
    return f"{sys.executable} -m pip install {top.replace('_', '-')}", None


def parse_value(text):
    import json

    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_args(pairs):
    out = {}
    for p in pairs:
        if "=" not in p:
            raise ValueError(f"environment argument {p!r} is not key=value")
        k, v = p.split("=", 1)
        out[k.strip()] = parse_value(v)
    return out


def make(adapter, name, args):
    if adapter not in ADAPTERS:
        raise ValueError(f"unknown adapter {adapter!r}; known: {', '.join(sorted(ADAPTERS))}")
    try:
        mod = importlib.import_module(ADAPTERS[adapter][0])
        return mod.make(name, dict(args))
    except ModuleNotFoundError as e:
        if e.name is None or e.name == "marie_bridge" or e.name.startswith("marie_bridge."):
            raise
        pip, script = pip_fix(e.name, adapter)
        msg = (f"Python package providing module '{e.name}' is not installed in {sys.executable} "
               f"(needed by adapter '{adapter}'). Fix: {pip}")
        if script:
            msg += f"  (or, for the default venv: {script})"
        raise MissingPackage(e.name, adapter, pip, msg) from e
