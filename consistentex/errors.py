"""The exception hierarchy of consistentex.

Every message says what was received and what was expected, so the CLI can print it as one
line (exit code 2) without a traceback.
"""

from __future__ import annotations


class ConsistentexError(Exception):
    """Base class of every error consistentex raises on purpose."""


class InputError(ConsistentexError, ValueError):
    """Bad user input: a file, an array or a parameter that does not meet its contract."""


class MeshError(InputError):
    """A mesh file that cannot be loaded or does not describe a usable triangle mesh."""


class ViewsError(InputError):
    """Imported views (``transforms.json`` and images) that are malformed or inconsistent."""


class ConfigError(InputError):
    """A configuration file or override that does not validate."""


class StoreError(ConsistentexError):
    """A run store that belongs to another mesh or config, or is corrupted."""


class SolverError(ConsistentexError):
    """A numerical solver (SDP, QP, MRF) that failed or returned an unusable result."""


class RenderError(ConsistentexError):
    """Headless OpenGL could not be set up or a render pass failed."""
