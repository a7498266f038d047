"""The one hash of the project's records: configs, stage keys, run and sweep identities."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def stable_hash(obj: Any) -> str:
    """16 hex digits of the SHA-256 of ``obj`` as canonical JSON (keys sorted; anything JSON
    cannot hold written with ``str``): equal for equal records across processes and runs. A
    pydantic model is hashed as its JSON dump."""
    if hasattr(obj, "model_dump"):
        obj = obj.model_dump(mode="json")
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def array_hash(arrays: dict) -> str:
    """16 hex digits of the SHA-256 of the values of ``arrays`` (name, dtype, shape and bytes of
    each, by name): a stage's content fingerprint (``StageSpec.content``)."""
    import numpy as np

    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}:".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
