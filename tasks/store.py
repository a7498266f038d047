"""The run store: one zarr v3 store per mesh run, the single source of truth between stages.

Layout (the brackets of DESIGN.md's data flow)::

    run.zarr/                      attrs: mesh fingerprint, config hash, format version
      render/                      G-buffers: face_id (n,H,W) int32, bary (n,H,W,3) f32,
                                   depth (n,H,W) f32, normal (n,H,W,3) f32, mask (n,H,W) bool,
                                   albedo (n,H,W,3) u8 (when the mesh is textured), cameras
      views/                       Stage I: images (n,H,W,3) u8 sRGB, masks (n,H,W) bool,
                                   clean (n,H,W,3) u8 ground truth (synthetic runs only)
      select/                      Stage II: indices (k,), z_rounds, scores, consistency
      iter/<t>/color|flow|warp|labels   Stage III a-c and IV of alternation t
      bake/, metrics/              the final texture and measurements

Every array is chunked one view (or one pair) per chunk along its first axis, so tasks running
in different processes write disjoint chunks safely (zarr 3 is safe across processes only for
chunk-aligned writes; arrays are created in the parent first).

A stage group is complete only when its attrs hold the completion marker
``{"complete": true, "config_hash": ..., "inputs": ...}``, written after every array; a stage
killed half-way has no marker, so it is redone (its group is cleared first), never read.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from consistentex.errors import StoreError

FORMAT_VERSION = 1


def config_hash(obj: Any) -> str:
    """Stable 16-hex-digit hash of a JSON-able object (a resolved config, say)."""
    if hasattr(obj, "model_dump"):
        obj = obj.model_dump(mode="json")
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class RunStore:
    """One mesh run's zarr store. Open with :meth:`open`."""

    def __init__(self, root: zarr.Group, path: Path):
        self.root = root
        self.path = path

    @classmethod
    def open(cls, path: str | Path, mesh_fingerprint: str, run_config_hash: str, create: bool = True) -> "RunStore":
        """Open or create the store at ``path`` for this mesh and config.

        Raises :class:`StoreError` when the store at ``path`` was made for another mesh or
        another config, or is not a consistentex store.
        """
        p = Path(path)
        if p.exists():
            try:
                root = zarr.open_group(str(p), mode="r+")
            except Exception as exc:
                raise StoreError(f"{p} exists but is not a zarr store: {exc}") from None
            attrs = dict(root.attrs)
            if attrs.get("format") != FORMAT_VERSION:
                raise StoreError(f"{p} is not a consistentex run store (format {attrs.get('format')!r}, expected {FORMAT_VERSION})")
            if attrs.get("mesh") != mesh_fingerprint:
                raise StoreError(f"run store {p} was made for another mesh (fingerprint {attrs.get('mesh')}, this mesh {mesh_fingerprint}); use a new --out")
            if attrs.get("config_hash") != run_config_hash:
                raise StoreError(f"run store {p} was made with another config (hash {attrs.get('config_hash')}, now {run_config_hash}); use a new --out or the same config")
            return cls(root, p)
        if not create:
            raise StoreError(f"run store not found: {p}")
        p.parent.mkdir(parents=True, exist_ok=True)
        root = zarr.open_group(str(p), mode="w")
        root.attrs.update({"format": FORMAT_VERSION, "mesh": mesh_fingerprint, "config_hash": run_config_hash})
        return cls(root, p)

    @classmethod
    def open_existing(cls, path: str | Path) -> "RunStore":
        """Open a store without checking mesh or config (for workers and readers)."""
        p = Path(path)
        try:
            return cls(zarr.open_group(str(p), mode="r+"), p)
        except Exception as exc:
            raise StoreError(f"cannot open run store {p}: {exc}") from None

    # --- stages -----------------------------------------------------------------------------

    def is_complete(self, stage: str, stage_hash: str, inputs: str = "") -> bool:
        """True when ``stage`` holds a completion marker matching this config and inputs."""
        if stage not in self.root:
            return False
        m = dict(self.root[stage].attrs).get("marker")
        return bool(m) and m.get("complete") is True and m.get("config_hash") == stage_hash and m.get("inputs") == inputs

    def begin_stage(self, stage: str) -> zarr.Group:
        """Clear any earlier (possibly half-written) content of ``stage`` and return its group."""
        if stage in self.root:
            del self.root[stage]
            leftover = self.path / stage
            if leftover.exists():
                shutil.rmtree(leftover)
        return self.root.require_group(stage)

    def create_array(self, stage: str, name: str, shape: tuple, dtype, chunk_first: int | None = 1) -> zarr.Array:
        """Create ``stage/name`` chunked ``chunk_first`` items (views, pairs) along axis 0, or as
        one chunk when ``chunk_first`` is None (per-face or per-vertex arrays, textures)."""
        g = self.root.require_group(stage)
        if chunk_first is None or not len(shape):
            chunks = tuple(max(1, d) for d in shape) or None
        else:
            chunks = (max(1, min(chunk_first, shape[0] or 1)),) + tuple(max(1, d) for d in shape[1:])
        return g.create_array(name, shape=shape, dtype=dtype, chunks=chunks, overwrite=True)

    def write_array(self, stage: str, name: str, value: np.ndarray, chunk_first: int | None = None) -> None:
        """Write ``value`` as ``stage/name``: one chunk, or ``chunk_first`` items per chunk."""
        a = np.asarray(value)
        if a.ndim == 0:
            a = a.reshape(1)
        arr = self.create_array(stage, name, a.shape, a.dtype, chunk_first)
        arr[...] = a

    def write_stage(self, stage: str, arrays: dict[str, np.ndarray], stage_hash: str, inputs: str = "",
                    attrs: dict | None = None, per_view: tuple[str, ...] | bool = ()) -> None:
        """Write a whole stage at once: clear, write every array, then the marker (last).

        ``per_view`` names the arrays stored one view per chunk (``True``: all of them); the
        rest are stored as one chunk each.
        """
        self.begin_stage(stage)
        for k, v in arrays.items():
            self.write_array(stage, k, v, 1 if (per_view is True or k in per_view) else None)
        if attrs:
            self.root[stage].attrs.update(attrs)
        self.mark_complete(stage, stage_hash, inputs)

    def mark_complete(self, stage: str, stage_hash: str, inputs: str = "") -> None:
        self.root.require_group(stage).attrs["marker"] = {"complete": True, "config_hash": stage_hash, "inputs": inputs}

    def read(self, stage: str, name: str, index: Any = ...) -> np.ndarray:
        try:
            arr = self.root[f"{stage}/{name}"]
        except KeyError:
            raise StoreError(f"run store {self.path} has no array {stage}/{name} (has the stage run?)") from None
        return np.asarray(arr[index])

    def has(self, stage: str, name: str | None = None) -> bool:
        key = stage if name is None else f"{stage}/{name}"
        return key in self.root

    def attrs(self, stage: str) -> dict:
        return dict(self.root[stage].attrs) if stage in self.root else {}

    def fingerprint(self, stage: str) -> str:
        """The completion marker hash of ``stage`` (the input fingerprint of what follows it)."""
        m = self.attrs(stage).get("marker") or {}
        return f"{stage}:{m.get('config_hash')}:{m.get('inputs')}"
