"""The run store: one zarr v3 store per mesh run, the single source of truth between stages.

Layout (the brackets of DESIGN.md's data flow; n candidates, k selected, F faces, P pairs; the one
place it is written down)::

    run.zarr/                      attrs: format version, mesh fingerprint, config, run (paths),
                                   finished_run (identity and groups of the last run that ended)
      imported/                    imported runs only: images (n,H,W,3) u8, masks (n,H,W) bool as
                                   read, camera_K, camera_R, camera_t, camera_size; attrs: names
      cameras/                     K (n,3,3), R (n,3,3), t (n,3), size (n,2): the candidate cameras
      render/                      G-buffers: face_id (n,H,W) int32, bary (n,H,W,3) f32,
                                   depth (n,H,W) f32, normal (n,H,W,3) f32, mask (n,H,W) bool
      views/                       Stage I: images (n,H,W,3) u8 sRGB, masks (n,H,W) bool,
                                   clean (n,H,W,3) u8 ground truth (synthetic runs only);
                                   attrs: source, ground truth, perturbation record
      select/                      Stage II: indices (k,) candidate indices (all n when off),
                                   scores, consistency, z_rounds
      iter/0/color/                Stage III a (method 'full', once): images (k,H,W,3) u8, c0, c1
                                   (k,3,L,L), views (k,) candidate indices; attrs: residuals
      iter/<t>/flow/               Stage III b (t = 0; t >= 1 only with alternation.reflow or .residual):
                                   pairs (P,2) int64 (i, j), i < j, candidate indices;
                                   f_ij, f_ji (P,H,W,2) f32 flows in view i's / j's frame
                                   (consistentex.align.pairs); mask_i, mask_j (P,H,W) bool O_ij,
                                   O_ji; overlap_px (P,) estimated overlap (its cost); the
                                   fan-out arrays every fan-out stage has (tasks.runner):
                                   seconds (P,) and cpu_seconds (P,) of each pair in its task,
                                   task_span (P,2) its epoch start/end, done (P,) bool, set after
                                   its other arrays;
                                   attrs: pending (the config hash and inputs the arrays were
                                   prepared for), order (the pairs' computing order, largest
                                   first), item_arrays, n_items, prepare_seconds,
                                   prepare_cpu_seconds, item_seconds_sum/max, wall_seconds,
                                   cpu_seconds, n_pairs, selected
      iter/<t>/warp/               Stage III c: images (k,H,W,3) u8, masks (k,H,W), displacement
                                   (k,H,W,2) f32, controls (k,2,L,L) f64 (start of iteration t+1's
                                   warp); attrs: residuals, Gauss-Newton objective, warm_start
      iter/<t>/labels/             Stage IV: labels (F,) candidate indices (-1: none); attrs: energy,
                                   lower bound per TRW-S iteration, changed_fraction
      iter/<t+1>/focus/            the cuts of iter/<t>/labels dilated by l px: pairs (P,2),
                                   focus_i, focus_j (P,H,W) bool (read by iter/<t+1>/warp, and
                                   iter/<t+1>/flow with alternation.reflow or .residual)
      labels/                      the final per-face labels (F,) candidate indices, of the
                                   baseline or of the last alternation; attrs: images_from (the
                                   group whose images the bake uses), per-iteration table
      bake/                        texture (S,S,3) u8, vertices, faces, uv of the atlas
      metrics/                     held-out renders: result, truth, mask, face_id; attrs: metrics
      report/                      no arrays: the marker of report.html; attrs: path
      timings/                     attrs only: wall seconds, CPU seconds (<group>_cpu_s) and
                                   peak RSS (MB, <group>_peak_rss_mb) of every stage
      flow_timings/                attrs only: the flow's own timings (its total) for the report

The stages that write these groups, in order: :mod:`consistentex.tasks.specs`.

Every array is chunked one view (or one pair) per chunk along its first axis, so tasks running
in different processes write disjoint chunks safely (zarr 3 is safe across processes only for
chunk-aligned writes; arrays are created in the parent first).

A stage group is complete only when its attrs hold the completion marker
``{"complete": true, "config_hash": ..., "inputs": ..., "arrays": {name: {"shape", "dtype"}}}``,
written after every array has been verified (present, with its shape and dtype, every chunk
written: empty chunks are written too, see below); a stage killed half-way has no marker, so it
is redone (its group is cleared first), never read. :meth:`RunStore.is_complete` checks the
arrays of the marker again, so a store inconsistent anyway (a marker whose data went missing) is
repaired by rerunning exactly the stages whose data is missing.

The markers are the only cache key: a store accepts any config (a changed field reruns the
stages whose marker names it, and what follows them); it refuses only another mesh.

One run at a time: a run holds :func:`run_lock` on its run folder (``fcntl.flock`` on
``<run folder>/.consistentex.lock``, released by the OS when the process ends, however it ends).
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import zarr

from consistentex.errors import StoreError
from consistentex.hashing import stable_hash

FORMAT_VERSION = 1
LOCK_FILE = ".consistentex.lock"

# Every chunk is written, fill value or not, so that "all chunks present" is a cheap, exact test
# of a complete array (zarr 3 skips chunks equal to the fill value by default). Set on import, so
# every process that writes to a store (Dask workers included) does the same.
zarr.config.set({"array.write_empty_chunks": True})


class RunBusyError(StoreError):
    """Another process holds the run folder's lock."""


def _lock_holder(path: Path) -> str:
    try:
        info = path.read_text().strip()
    except OSError:
        info = ""
    return f" ({info})" if info else ""


@contextmanager
def run_lock(folder: str | Path, wait: bool = False, on_wait: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the lock of run folder ``folder`` (created when missing) for the ``with`` block.

    ``fcntl.flock`` on ``folder/.consistentex.lock``: exclusive, released by the OS when the
    process dies. The file holds the holder's pid (for the message) and is never removed.

    Parameters
    ----------
    wait : block until the holder is done instead of raising
    on_wait : called once with a one-line message when ``wait`` and the folder is busy

    Raises
    ------
    RunBusyError
        The folder is locked by another process and ``wait`` is False.
    StoreError
        ``folder`` exists and is not a directory, or the lock file cannot be created.
    """
    d = Path(folder)
    if d.exists() and not d.is_dir():
        raise StoreError(f"run folder {d} exists and is not a directory; give --out a folder")
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd = os.open(d / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise StoreError(f"cannot write to run folder {d}: {exc.strerror or exc}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StoreError(f"cannot lock run folder {d}: {exc.strerror or exc}") from None
            msg = f"run folder {d} is in use by another consistentex run{_lock_holder(d / LOCK_FILE)}"
            if not wait:
                raise RunBusyError(f"{msg}; wait for it to finish (or pass --wait), or use another --out") from None
            if on_wait is not None:
                on_wait(f"{msg}; waiting for it to finish")
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}".encode(), 0)
        yield d
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def config_hash(obj: Any) -> str:
    """Stable 16-hex-digit hash of a JSON-able object (a resolved config, say):
    :func:`consistentex.hashing.stable_hash`, the project's one record hash."""
    return stable_hash(obj)


class RunStore:
    """One mesh run's zarr store. Open with :meth:`open`."""

    def __init__(self, root: zarr.Group, path: Path):
        self.root = root
        self.path = path

    @classmethod
    def open(cls, path: str | Path, mesh_fingerprint: str, run_config_hash: str = "", create: bool = True) -> "RunStore":
        """Open or create the store at ``path`` for this mesh.

        Any config is accepted: the per-stage markers decide what is reused. ``run_config_hash``
        is recorded in the root attrs (the config of the latest run) and checked nowhere.

        Raises :class:`StoreError` when the store at ``path`` was made for another mesh, or is
        not a consistentex store.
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
                root.attrs["config_hash"] = run_config_hash
            return cls(root, p)
        if not create:
            raise StoreError(f"run store not found: {p}")
        p.parent.mkdir(parents=True, exist_ok=True)
        root = zarr.open_group(str(p), mode="w")
        root.attrs.update({"format": FORMAT_VERSION, "mesh": mesh_fingerprint, "config_hash": run_config_hash})
        return cls(root, p)

    @classmethod
    def open_existing(cls, path: str | Path, mode: str = "r+") -> "RunStore":
        """Open a store without checking mesh or config (for workers and readers; ``mode="r"``
        to read only)."""
        p = Path(path)
        try:
            return cls(zarr.open_group(str(p), mode=mode), p)
        except Exception as exc:
            raise StoreError(f"cannot open run store {p}: {exc}") from None

    # --- stages -----------------------------------------------------------------------------

    def is_complete(self, stage: str, stage_hash: str, inputs: str = "") -> bool:
        """True when ``stage`` holds a completion marker matching this config and inputs and
        every array the marker lists is still there, whole (:meth:`intact`)."""
        if stage not in self.root:
            return False
        m = dict(self.root[stage].attrs).get("marker")
        if not (bool(m) and m.get("complete") is True and m.get("config_hash") == stage_hash and m.get("inputs") == inputs):
            return False
        return self.intact(stage)

    def stage_state(self, stage: str) -> str:
        """``"absent"`` (no such group), ``"unfinished"`` (no completion marker: never finished,
        or being redone), ``"damaged"`` (marked complete but some data is missing: :meth:`intact`
        is False) or ``"complete"``."""
        if stage not in self.root:
            return "absent"
        if (self.attrs(stage).get("marker") or {}).get("complete") is not True:
            return "unfinished"
        return "complete" if self.intact(stage) else "damaged"

    def complete_groups(self) -> list[str]:
        """Every group of the store (nested ones as ``iter/0/color``) with a completion marker."""
        out = []

        def walk(group, prefix):
            for name, sub in group.groups():
                path = f"{prefix}{name}"
                if (dict(sub.attrs).get("marker") or {}).get("complete") is True:
                    out.append(path)
                walk(sub, path + "/")

        walk(self.root, "")
        return sorted(out)

    def intact(self, stage: str) -> bool:
        """True when ``stage`` has a completion marker and every array it lists exists with the
        recorded shape and dtype and all of its chunks (a marker without an array list, from an
        older store, counts as not intact, so the stage is redone)."""
        m = self.attrs(stage).get("marker") or {}
        arrays = m.get("arrays")
        if m.get("complete") is not True or not isinstance(arrays, dict):
            return False
        try:
            return self._problems(stage, arrays) == []
        except Exception:  # unreadable metadata: the stage is redone
            return False

    def _problems(self, stage: str, expected: dict) -> list[str]:
        out = []
        for name, spec in expected.items():
            key = f"{stage}/{name}"
            if key not in self.root:
                out.append(f"{key} is missing")
                continue
            a = self.root[key]
            if list(a.shape) != list(spec["shape"]) or str(a.dtype) != spec["dtype"]:
                out.append(f"{key} is {a.dtype}{list(a.shape)}, expected {spec['dtype']}{list(spec['shape'])}")
            elif a.nchunks_initialized != a.nchunks:
                out.append(f"{key} has {a.nchunks_initialized} of {a.nchunks} chunks")
        return out

    def verify(self, stage: str, arrays: dict[str, tuple] | None = None) -> dict:
        """Check the arrays of ``stage`` and return the manifest a marker records.

        ``arrays``: ``{name: (shape, dtype)}`` that must be there; None = every array of the
        group as it stands (each must still have all its chunks). Raises :class:`StoreError`
        naming what is missing or wrong.
        """
        g = self.root.require_group(stage)
        if arrays is None:
            names = sorted(k for k, _ in g.arrays())
            arrays = {k: (g[k].shape, g[k].dtype) for k in names}
        manifest = {k: {"shape": [int(x) for x in shp], "dtype": str(np.dtype(dt))} for k, (shp, dt) in arrays.items()}
        problems = self._problems(stage, manifest)
        if problems:
            raise StoreError(f"run store {self.path}: stage {stage!r} is not complete: {'; '.join(problems)}")
        return manifest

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
                    attrs: dict | None = None, per_view: tuple[str, ...] | bool = (), content: str | None = None) -> None:
        """Write a whole stage at once: clear, write every array, then the marker (last).

        ``per_view`` names the arrays stored one view per chunk (``True``: all of them); the
        rest are stored as one chunk each. ``content``: the hash of the arrays that the stages after
        it depend on (:meth:`fingerprint`).
        """
        self.begin_stage(stage)
        expected = {}
        for k, v in arrays.items():
            self.write_array(stage, k, v, 1 if (per_view is True or k in per_view) else None)
            a = np.asarray(v)
            expected[k] = (a.shape if a.ndim else (1,), a.dtype)
        if attrs:
            self.root[stage].attrs.update(attrs)
        self.mark_complete(stage, stage_hash, inputs, expected, content)

    def mark_complete(self, stage: str, stage_hash: str, inputs: str = "", arrays: dict[str, tuple] | None = None,
                      content: str | None = None) -> None:
        """Write the completion marker of ``stage``, after :meth:`verify` (``arrays`` as there:
        None = every array of the group; ``content`` as :meth:`write_stage`). Raises
        :class:`StoreError` instead of marking a stage whose data is missing."""
        manifest = self.verify(stage, arrays)
        marker = {"complete": True, "config_hash": stage_hash, "inputs": inputs, "arrays": manifest}
        if content is not None:
            marker["content"] = content
        self.root.require_group(stage).attrs["marker"] = marker

    def read(self, stage: str, name: str, index: Any = ...) -> np.ndarray:
        """The array ``stage/name``, or ``[index]`` of it: a 1-D list or array of positions (or a
        boolean mask) along the first axis goes through :func:`_take_first_axis`, anything else
        (an int, a slice, a tuple of them) to zarr as it is."""
        try:
            arr = self.root[f"{stage}/{name}"]
        except KeyError:
            raise StoreError(f"run store {self.path} has no array {stage}/{name} (has the stage run?)") from None
        if isinstance(index, (list, np.ndarray)) and np.ndim(index) == 1:
            return _take_first_axis(arr, np.asarray(index))
        return np.asarray(arr[index])

    def has(self, stage: str, name: str | None = None) -> bool:
        key = stage if name is None else f"{stage}/{name}"
        return key in self.root

    def attrs(self, stage: str) -> dict:
        return dict(self.root[stage].attrs) if stage in self.root else {}

    def fingerprint(self, stage: str) -> str:
        """The completion marker hash of ``stage`` (the input fingerprint of what follows it): its
        config hash and inputs, or, for a stage whose marker holds the hash of its content
        (``StageSpec.content``), that hash and its inputs."""
        m = self.attrs(stage).get("marker") or {}
        if m.get("content") is not None:
            return f"{stage}:={m['content']}:{m.get('inputs')}"
        return f"{stage}:{m.get('config_hash')}:{m.get('inputs')}"


def _take_first_axis(arr, idx: np.ndarray) -> np.ndarray:
    """``arr[idx]`` for an integer array ``idx`` along the first axis, as zarr's orthogonal
    selection gives it but 3-4x faster: zarr's fancy indexing costs more than decoding the chunks
    (23 of 24 views' barycentrics at 512 px: 0.8 s against 0.2 s). A dense index reads the
    contiguous block it spans, a sparse one its rows one by one."""
    if idx.dtype == bool:
        idx = np.flatnonzero(idx)
    idx = idx.astype(np.int64).reshape(-1)
    n = arr.shape[0]
    if idx.size == 0:
        return np.asarray(arr[0:0])
    idx = np.where(idx < 0, idx + n, idx)
    if idx.min() < 0 or idx.max() >= n:
        raise IndexError(f"index {idx.tolist()} out of range for {n} rows of {arr.name}")
    lo, hi = int(idx.min()), int(idx.max()) + 1
    if 2 * idx.size >= hi - lo:
        return np.asarray(arr[lo:hi])[idx - lo]
    return np.stack([np.asarray(arr[int(k)]) for k in idx])
