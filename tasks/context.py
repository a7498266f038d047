"""What every task needs to find its run: the store, the resolved config and the mesh.

Tasks receive only the store path (a short string Prefect can hash and Dask can pickle); the
config and the mesh's location live in the store's root attributes. Meshes are loaded once per
process and reused by later tasks in the same worker.
"""

from __future__ import annotations

import functools
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from consistentex.cameras import Camera, unstack_cameras
from consistentex.config import RunConfig
from consistentex.mesh import Mesh, load_mesh

from .store import RunStore, config_hash


@functools.lru_cache(maxsize=4)
def _cached_mesh(path: str, mtime: float, max_faces: int, missing_texture: str = "error") -> Mesh:
    return load_mesh(path, max_faces=max_faces, missing_texture=missing_texture)


@dataclass
class RunContext:
    store: RunStore
    config: RunConfig
    mesh_path: str
    out_dir: Path
    texture: str | None
    views_path: str | None
    _cameras: list | None = field(default=None, init=False, repr=False)

    @classmethod
    def create(cls, store_path: str | Path, mesh: Mesh, mesh_path: str, config: RunConfig, out_dir: str | Path,
               texture: str | None = None, views_path: str | None = None) -> "RunContext":
        run = {"mesh_path": str(mesh_path), "texture": texture, "views_path": views_path, "out_dir": str(out_dir)}
        store = RunStore.open(store_path, mesh.fingerprint(), config_hash({"config": config.model_dump(mode="json"), **run}))
        store.root.attrs.update({"config": config.model_dump(mode="json"), "run": run})
        return cls(store, config, str(mesh_path), Path(out_dir), texture, views_path)

    def record_finished(self) -> None:
        """Say in the store that this run ended with every output written: the run's identity
        (:func:`run_identity`) and the groups complete now. A later command with the same
        identity finds it with :func:`finished_run` without starting anything."""
        self.store.root.attrs["finished_run"] = {
            "key": run_identity(self.store.root.attrs.get("mesh", ""), self.config, self.run_paths()),
            "groups": self.store.complete_groups()}

    def forget_finished(self) -> None:
        """A run is starting: until it ends, the store holds no finished run."""
        if "finished_run" in self.store.root.attrs:
            del self.store.root.attrs["finished_run"]

    def run_paths(self) -> dict:
        return {"mesh_path": self.mesh_path, "texture": self.texture, "views_path": self.views_path,
                "out_dir": str(self.out_dir)}

    @classmethod
    def load(cls, store_path: str | Path) -> "RunContext":
        store = RunStore.open_existing(store_path)
        attrs = dict(store.root.attrs)
        run = attrs["run"]
        return cls(store, RunConfig.model_validate(attrs["config"]), run["mesh_path"], Path(run["out_dir"]),
                   run.get("texture"), run.get("views_path"))

    @property
    def mesh(self) -> Mesh:
        p = self.mesh_path
        missing = "warn" if getattr(self.config, "allow_missing_texture", False) else "error"
        return _cached_mesh(p, os.path.getmtime(p), self.config.max_faces, missing)

    def cameras(self) -> list[Camera]:
        """The candidate cameras of the run (read from the store once per context)."""
        if self._cameras is None:
            self._cameras = unstack_cameras({k: self.store.read("cameras", k) for k in ("K", "R", "t", "size")})
        return self._cameras


def run_paths(mesh: str, out: str, views: str | None = None, texture: str | None = None) -> dict:
    """The input and output paths of a run as its store records them (absolute)."""
    return {"mesh_path": str(Path(mesh).resolve()), "texture": str(Path(texture).resolve()) if texture else None,
            "views_path": str(Path(views).resolve()) if views else None, "out_dir": str(Path(out).resolve())}


def run_identity(mesh_fingerprint: str, config: RunConfig, paths: dict) -> str:
    """What a finished run's outputs depend on: the mesh, every config section but ``runtime``
    (where work runs changes no result), the run's paths and the package version."""
    from consistentex import __version__

    cfg = config.model_dump(mode="json")
    cfg.pop("runtime", None)
    return config_hash({"mesh": mesh_fingerprint, "config": cfg, "paths": paths, "version": __version__})


#: The files a finished run has written outside its store: every stage spec's ``outputs``
#: (bake: the exports; views: the candidates' transforms.json; metrics; report), relative to the
#: run folder (tests/tasks check it against the registry).
FINISHED_OUTPUTS = ("textured.glb", "textured.obj", "textured.mtl", "textured.png", "candidates/transforms.json",
                    "metrics.json", "report.html")


def finished_run(out: str | Path, mesh_fingerprint: str, config: RunConfig, paths: dict) -> dict | None:
    """The metrics of the run in ``out`` when it finished with exactly this identity and nothing
    of it is missing since (every group it completed still intact, its output files there);
    else None. Reads only: no store is created or changed, nothing heavy is imported."""
    import json

    out = Path(out)
    if not all((out / f).is_file() for f in FINISHED_OUTPUTS) or not (out / "run.zarr").is_dir():
        return None
    try:
        store = RunStore.open_existing(out / "run.zarr", mode="r")
        rec = dict(store.root.attrs).get("finished_run") or {}
        if rec.get("key") != run_identity(mesh_fingerprint, config, paths):
            return None
        if not rec.get("groups") or not all(store.intact(g) for g in rec["groups"]):
            return None
        return json.loads((out / "metrics.json").read_text())
    except Exception:  # anything unreadable: the normal run decides
        return None


def thread_limits() -> None:
    """One BLAS/torch/numba thread per worker process: two workers must not fight over two cores."""
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, "1")
    # Only a torch that is already loaded: importing it here cost every task process ~1 s.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))


def as_index(a) -> np.ndarray:
    return np.asarray(a, dtype=np.int64).reshape(-1)
