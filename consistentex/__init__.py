"""consistentex: consistent textures for 3D meshes from inconsistent views.

The public functions are importable from the package root; heavy submodules load on first use.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> submodule that defines it
_EXPORTS = {
    "ConsistentexError": "errors",
    "InputError": "errors",
    "MeshError": "errors",
    "ViewsError": "errors",
    "ConfigError": "errors",
    "StoreError": "errors",
    "SolverError": "errors",
    "RenderError": "errors",
    "Mesh": "mesh",
    "load_mesh": "mesh",
    "validate_mesh": "mesh",
    "Camera": "cameras",
    "default_rig": "rig",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'consistentex' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
