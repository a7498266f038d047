"""Shared fixtures: real meshes from ../shared/data/meshes and small renders of them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

# One thread per process for BLAS/torch/numba: two workers on two cores must not fight.
for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

REPO = Path(__file__).resolve().parents[1]
MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", REPO.parent / "shared" / "data" / "meshes"))


def mesh_path(*parts: str) -> Path:
    p = MESHES.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared mesh data not found: {p}")
    return p


@pytest.fixture(scope="session")
def prefect_harness():
    """Prefect's test harness (a temporary API server and database), started once per session
    when a test asks for it (every test under tests/flows does)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=300):
        yield


@pytest.fixture(scope="session")
def cli_env(prefect_harness, tmp_path_factory):
    """Environment of ``consistentex`` CLI processes: the session's Prefect server (no
    temporary server per process, which costs each run its start-up), a private cache folder
    (no kept server of the user's is picked up), one thread per library."""
    from prefect.settings import PREFECT_API_URL

    url = PREFECT_API_URL.value()
    assert url, "prefect_test_harness should provide an API"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    cache = tmp_path_factory.mktemp("cache")
    env.update(PREFECT_API_URL=str(url), XDG_CACHE_HOME=str(cache), PREFECT_HOME=str(cache / "prefect"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false", OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    return env


@pytest.fixture(scope="session")
def spot():
    from consistentex.mesh import load_mesh

    return load_mesh(mesh_path("spot", "spot_triangulated.obj"), texture=mesh_path("spot", "spot_texture.png"))


@pytest.fixture(scope="session")
def spot_render(spot):
    """spot seen by the default rig at 96x96: (mesh, cameras, gbuffers)."""
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    cams = default_rig(RigConfig(width=96, height=96))
    return spot, cams, render_gbuffers(spot, cams)


@pytest.fixture(scope="session")
def duck():
    from consistentex.mesh import load_mesh

    return load_mesh(mesh_path("duck", "Duck.glb"))


def nearest_hits(mesh, origin: np.ndarray, dirs: np.ndarray, edge_eps: float = 0.0,
                 chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force ray cast (Moeller-Trumbore, every triangle tested): the ray parameter
    ``t (N,) float64`` of the nearest hit of each ray ``origin (3,) + t * dirs (N, 3)`` and its
    face ``(N,) int64`` (``inf`` and -1 for a miss). ``edge_eps`` widens every triangle by that
    much in barycentric terms (points exactly on an edge then hit it)."""
    tri = mesh.unit_vertices[mesh.faces]
    A, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    t_hit = np.full(len(dirs), np.inf)
    fid = np.full(len(dirs), -1)
    for s in range(0, len(dirs), chunk):
        dd = dirs[s : s + chunk][:, None, :]
        p = np.cross(dd, e2[None])
        det = (e1[None] * p).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(det) < 1e-15, np.nan, det)
            tv = (origin - A)[None]
            u = (tv * p).sum(-1) * inv
            q = np.cross(tv, e1[None])
            v = (dd * q).sum(-1) * inv
            t = (e2[None] * q).sum(-1) * inv
            ok = (u >= -edge_eps) & (v >= -edge_eps) & (u + v <= 1 + edge_eps) & (t > 1e-9)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        best = t[np.arange(len(j)), j]
        hit = np.isfinite(best)
        t_hit[s : s + chunk] = best
        fid[s : s + chunk][hit] = j[hit]
    return t_hit, fid


def brute_force_face_ids(mesh, cam, row_step: int = 1) -> np.ndarray:
    """Independent reference: nearest ray-triangle hit of every pixel ray (of every
    ``row_step``-th pixel row), all triangles tested; ``(H // row_step, W)``."""
    o, d = cam.pixel_rays()
    d = d[::row_step]
    rows = d.shape[0]
    _, fid = nearest_hits(mesh, o, d.reshape(-1, 3))
    return fid.reshape(rows, cam.width)
