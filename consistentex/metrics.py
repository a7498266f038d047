"""Quality metrics of a textured result, held-out evaluation cameras and stage timers.

Image metrics compare ``(H, W, 3) uint8 sRGB`` renders (or stacks ``(n, H, W, 3)`` with
``(n, H, W) bool`` masks) over the masked pixels only, so that background and pixels a method
never claimed to colour do not count:

* :func:`masked_psnr`: ``10 log10(255^2 / MSE)``, the MSE over every channel of every masked
  pixel of every view (one pooled MSE, not a mean of per-view PSNRs).
* :func:`masked_ssim`: skimage's SSIM map (Gaussian window, sigma 1.5, 11 taps, Wang et al.
  2004 constants) averaged over the mask eroded by the window radius, so that no window that
  reaches outside the mask contributes. With an all-True mask this is skimage's mean SSIM.
* :func:`seam_error`: the colour jump across label boundaries (Stage IV cuts) against the jump
  across ordinary face edges inside one label.
* :func:`coverage`: area-weighted fraction of faces labelled or seen.

:func:`held_out_cameras` are evaluation viewpoints that the default rig does not contain;
:func:`eval_cameras` are the ones a run is scored on (the metrics stage and the benchmarks that
rescore a run call it, so they agree); :func:`evaluate_texture` renders a result and the ground
truth from them and scores the pair.
:class:`StageTimer` records wall time and peak memory per named stage.
"""

from __future__ import annotations

import contextlib
import resource
import sys
import time
import tracemalloc
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np

from .cameras import Camera, intrinsics, look_at
from .errors import InputError
from .mesh import Mesh

# skimage's structural_similarity with gaussian_weights=True: sigma 1.5, truncate 3.5.
SSIM_SIGMA = 1.5
SSIM_RADIUS = int(3.5 * SSIM_SIGMA + 0.5)  # 5: the 11-tap window of Wang et al. 2004

# Elevations (degrees) of the held-out rings: between default_rig's rings (-25, 5, 35), at
# least 10 degrees from each of them, so no held-out view is a rig view at any azimuth.
HELD_OUT_ELEVATIONS = (15.0, -10.0)


# ----------------------------------------------------------------------------- validation


def _as_stack(a, b, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both images and the mask as ``(n, H, W, 3) uint8`` and ``(n, H, W) bool`` stacks."""
    a = np.asarray(a)
    b = np.asarray(b)
    if a.dtype != np.uint8 or b.dtype != np.uint8:
        raise InputError(f"images must be uint8 sRGB, got {a.dtype} and {b.dtype}")
    if a.shape != b.shape:
        raise InputError(f"images must have the same shape, got {a.shape} and {b.shape}")
    if a.ndim == 3:
        a, b = a[None], b[None]
    if a.ndim != 4 or a.shape[-1] != 3:
        raise InputError(f"images must be (H, W, 3) or (n, H, W, 3), got {np.asarray(b).shape}")
    if mask is None:
        m = np.ones(a.shape[:3], dtype=bool)
    else:
        m = np.asarray(mask)
        if m.ndim == 2:
            m = m[None]
        if m.shape != a.shape[:3]:
            raise InputError(f"mask must be (H, W) or (n, H, W) matching images {a.shape[:3]}, got {np.asarray(mask).shape}")
        m = m.astype(bool)
    return a, b, m


# ----------------------------------------------------------------------------- image metrics


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio over masked pixels, in dB.

    Parameters
    ----------
    a, b : (H, W, 3) or (n, H, W, 3) uint8 sRGB
    mask : (H, W) or (n, H, W) bool, optional
        Pixels that count (all of them when None). Stacks pool the squared errors of all views.

    Returns
    -------
    float
        ``10 log10(255^2 / MSE)``; ``inf`` when the masked pixels are identical.
    """
    a, b, m = _as_stack(a, b, mask)
    if not m.any():
        raise InputError("PSNR mask selects no pixels")
    d = a[m].astype(np.float64) - b[m].astype(np.float64)
    mse = float(np.mean(d * d))
    if mse == 0.0:
        return float("inf")
    return float(10.0 * np.log10(255.0**2 / mse))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """skimage's full SSIM map of two ``(H, W, 3) uint8 sRGB`` images, ``(H, W, 3) float64``.

    Gaussian window (sigma 1.5, radius 5), ``data_range=255``, population covariance.
    """
    from skimage.metrics import structural_similarity

    if min(a.shape[:2]) < 2 * SSIM_RADIUS + 1:
        raise InputError(f"SSIM needs images of at least {2 * SSIM_RADIUS + 1} px per side, got {a.shape[:2]}")
    _, S = structural_similarity(
        a, b, channel_axis=-1, data_range=255, gaussian_weights=True, sigma=SSIM_SIGMA,
        use_sample_covariance=False, full=True,
    )
    return S


def ssim_mask(mask: np.ndarray) -> np.ndarray:
    """``(H, W) bool`` pixels whose whole SSIM window lies inside ``mask`` and the image.

    The mask eroded by an 11x11 square (the Gaussian window's support), treating outside the
    image as outside the mask; for an all-True mask this is skimage's border crop.
    """
    from scipy.ndimage import binary_erosion

    k = 2 * SSIM_RADIUS + 1
    return binary_erosion(mask, structure=np.ones((k, k), dtype=bool), border_value=0)


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean structural similarity over masked pixels.

    Parameters
    ----------
    a, b : (H, W, 3) or (n, H, W, 3) uint8 sRGB
    mask : (H, W) or (n, H, W) bool, optional
        Pixels that count (all when None). The SSIM map is averaged over the mask eroded by the
        window radius (5 px), so pixels outside ``mask`` cannot change the value; stacks pool
        the map values of all views. Masks too thin to survive the erosion fall back to the
        uneroded mask (then outside pixels within 5 px do influence the value).

    Returns
    -------
    float
        In ``[-1, 1]``; 1 for identical masked content.
    """
    a, b, m = _as_stack(a, b, mask)
    if not m.any():
        raise InputError("SSIM mask selects no pixels")
    eroded = np.stack([ssim_mask(mk) for mk in m])
    use = eroded if eroded.any() else m
    total, count = 0.0, 0
    for k in range(len(a)):
        if not use[k].any():
            continue
        S = ssim_map(a[k], b[k])
        total += float(S[use[k]].sum(dtype=np.float64))
        count += int(use[k].sum()) * S.shape[-1]
    return total / count


# ----------------------------------------------------------------------------- seams and coverage


@dataclass(frozen=True)
class SeamStats:
    """Colour jumps between 4-adjacent foreground pixels of different faces.

    Attributes
    ----------
    seam : float
        Mean L2 colour difference, in ``[0, 255]`` sRGB units (a full black-to-white jump in one
        channel is 255, in all three 441.7), over pairs whose faces carry different labels;
        ``nan`` when there is no such pair.
    interior : float
        The same over pairs of different faces with the same label: the baseline of what an
        ordinary face edge looks like in this texture; ``nan`` when there is no such pair.
    n_seam_pairs, n_interior_pairs : int
    """

    seam: float
    interior: float
    n_seam_pairs: int
    n_interior_pairs: int

    @property
    def excess(self) -> float:
        """``seam - interior``: how much more visible label boundaries are than face edges."""
        return self.seam - self.interior

    def as_dict(self) -> dict:
        return {"seam": self.seam, "interior": self.interior, "excess": self.excess,
                "n_seam_pairs": self.n_seam_pairs, "n_interior_pairs": self.n_interior_pairs}


def seam_error(face_id: np.ndarray, labels: np.ndarray, rendered: np.ndarray) -> SeamStats:
    """Mean colour jump across label boundaries in rendered views, against a same-label baseline.

    Parameters
    ----------
    face_id : (n, H, W) or (H, W) int
        Visible face per pixel, ``-1`` on background.
    labels : (F,) int
        Label (source view) of each face; faces with a negative label are ignored.
    rendered : (n, H, W, 3) or (H, W, 3) uint8 sRGB
        The result rendered with the same cameras as ``face_id``.

    Returns
    -------
    SeamStats
        Over horizontally and vertically adjacent foreground pixel pairs of different faces.
    """
    fid = np.asarray(face_id)
    img = np.asarray(rendered)
    lab = np.asarray(labels).reshape(-1)
    if fid.ndim == 2:
        fid = fid[None]
    if img.ndim == 3:
        img = img[None]
    if fid.ndim != 3 or not np.issubdtype(fid.dtype, np.integer):
        raise InputError(f"face_id must be an (n, H, W) integer array, got {fid.dtype} {np.asarray(face_id).shape}")
    if img.shape != fid.shape + (3,) or img.dtype != np.uint8:
        raise InputError(f"rendered must be uint8 {fid.shape + (3,)} matching face_id, got {img.dtype} {img.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be integers, got {lab.dtype}")
    if fid.size and fid.max() >= len(lab):
        raise InputError(f"face_id refers to face {int(fid.max())} but labels has only {len(lab)} entries")
    lab_pix = np.where(fid >= 0, lab[np.maximum(fid, 0)], -1)
    col = img.astype(np.float64)
    seam_sum = inter_sum = 0.0
    n_seam = n_inter = 0
    for sa, sb in (((slice(None), slice(None), slice(None, -1)), (slice(None), slice(None), slice(1, None))),
                   ((slice(None), slice(None, -1), slice(None)), (slice(None), slice(1, None), slice(None)))):
        fa, fb = fid[sa], fid[sb]
        la, lb = lab_pix[sa], lab_pix[sb]
        pair = (fa >= 0) & (fb >= 0) & (fa != fb) & (la >= 0) & (lb >= 0)
        if not pair.any():
            continue
        d = np.linalg.norm(col[sa][pair] - col[sb][pair], axis=-1)
        cut = (la != lb)[pair]
        seam_sum += float(d[cut].sum())
        n_seam += int(cut.sum())
        inter_sum += float(d[~cut].sum())
        n_inter += int((~cut).sum())
    return SeamStats(
        seam=seam_sum / n_seam if n_seam else float("nan"),
        interior=inter_sum / n_inter if n_inter else float("nan"),
        n_seam_pairs=n_seam,
        n_interior_pairs=n_inter,
    )


def coverage(mesh: Mesh | np.ndarray, *, labels: np.ndarray | None = None, face_id: np.ndarray | None = None) -> float:
    """Area-weighted fraction of faces that are labelled or seen.

    Parameters
    ----------
    mesh : Mesh or (F,) float
        The mesh (unit-frame face areas are used) or the face areas themselves.
    labels : (F,) int, optional
        Per-face label; a face counts when its label is ``>= 0``.
    face_id : (n, H, W) int, optional
        Face ids of renders; a face counts when any pixel of any view shows it.
        Exactly one of ``labels`` and ``face_id`` must be given.

    Returns
    -------
    float in [0, 1]
    """
    areas = mesh.face_areas() if isinstance(mesh, Mesh) else np.asarray(mesh, dtype=np.float64).reshape(-1)
    if (labels is None) == (face_id is None):
        raise InputError("coverage needs exactly one of labels= or face_id=")
    if labels is not None:
        lab = np.asarray(labels).reshape(-1)
        if lab.shape != areas.shape:
            raise InputError(f"labels must have one entry per face ({len(areas)}), got {lab.shape}")
        covered = lab >= 0
    else:
        fid = np.asarray(face_id).reshape(-1)
        fid = fid[fid >= 0]
        if fid.size and fid.max() >= len(areas):
            raise InputError(f"face_id refers to face {int(fid.max())} of a mesh with {len(areas)} faces")
        covered = np.zeros(len(areas), dtype=bool)
        covered[fid] = True
    total = float(areas.sum())
    if total <= 0:
        raise InputError("coverage: the faces have zero total area")
    return float(areas[covered].sum() / total)


# ----------------------------------------------------------------------------- held-out cameras


def held_out_cameras(
    n: int = 8,
    width: int = 512,
    height: int = 512,
    seed: int | None = None,
    *,
    fov_deg: float = 40.0,
    margin: float = 1.08,
    up: str = "+y",
    elevations_deg: Sequence[float] = HELD_OUT_ELEVATIONS,
) -> list[Camera]:
    """Evaluation cameras (OpenCV, unit frame) that :func:`~consistentex.rig.default_rig` lacks.

    ``n`` cameras on rings at ``elevations_deg`` (cameras dealt round-robin over the rings),
    evenly spaced in azimuth, the first ring offset by a quarter of the default rig's 45-degree
    step and each next ring by a further half step of its own spacing. With the default
    elevations every camera is at least 10 degrees from every default-rig view whatever its
    azimuth, so ``seed`` (when not None) may rotate all rings by a random azimuth. Distance and
    intrinsics follow rig.py: the unit bounding sphere fills the smaller field of view times
    ``margin``, and every camera looks at the origin.
    """
    from .rig import _UP

    if int(n) < 1:
        raise InputError(f"held_out_cameras needs n >= 1, got {n}")
    if up not in _UP:
        raise InputError(f"up axis must be one of {sorted(_UP)}, got {up!r}")
    if not elevations_deg or any(abs(float(e)) >= 90 for e in elevations_deg):
        raise InputError(f"elevations must be a non-empty list strictly between -90 and 90 degrees, got {elevations_deg}")
    upv = np.array(_UP[up], dtype=np.float64)
    # The same horizontal frame as rig.default_rig, so azimuth 0 means the same direction.
    e1 = np.array([0.0, 0.0, 1.0]) if abs(upv[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = e1 - upv * np.dot(e1, upv)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(upv, e1)
    K = intrinsics(width, height, fov_deg)
    fov_min = 2 * np.arctan(min(width / (2 * K[0, 0]), height / (2 * K[1, 1])))
    dist = margin / np.sin(fov_min / 2)

    rings = len(elevations_deg)
    per_ring = [len(range(r, n, rings)) for r in range(rings)]
    rot = 0.0 if seed is None else float(np.random.default_rng(seed).uniform(0.0, 2 * np.pi))
    cams = []
    for r, elev in enumerate(elevations_deg):
        m = per_ring[r]
        if m == 0:
            continue
        el = np.deg2rad(float(elev))
        for a in range(m):
            az = rot + 2 * np.pi * (0.25 / 8 + (a + 0.5 * (r % 2)) / m)
            d = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * upv
            R, t = look_at(dist * d, np.zeros(3), upv)
            cams.append(Camera(K, R, t, width, height, name=f"heldout{len(cams):03d}"))
    return cams


def eval_cameras(config, cameras: Sequence[Camera], n: int | None = None) -> list[Camera]:
    """The held-out cameras a run is evaluated on (its metrics stage's, issue #26).

    :func:`held_out_cameras` with the run's seed and ``rig`` framing (``fov_deg``, ``margin``,
    ``up``), at the image size of the run's candidate cameras: ``cameras[0]``, not
    ``config.rig``, so that runs on imported views (whose size is theirs) are scored at their size.

    Parameters
    ----------
    config : consistentex.config.RunConfig (uses ``eval.held_out_views``, ``seed`` and ``rig``)
    cameras : the run's candidate cameras (one image size)
    n : how many; None: ``config.eval.held_out_views``

    Returns
    -------
    list of n :class:`~consistentex.cameras.Camera`, OpenCV convention, unit frame
    """
    if not cameras:
        raise InputError("eval_cameras needs the run's candidate cameras (for the image size), got none")
    rig = config.rig
    n = config.eval.held_out_views if n is None else n
    return held_out_cameras(n, cameras[0].width, cameras[0].height, seed=config.seed, fov_deg=rig.fov_deg,
                            margin=rig.margin, up=rig.up)


def view_angles_deg(a: Sequence[Camera], b: Sequence[Camera]) -> np.ndarray:
    """``(len(a), len(b)) float64`` angle in degrees between the directions (from the origin)
    of the camera centres of ``a`` and ``b``."""
    da = np.stack([c.center / np.linalg.norm(c.center) for c in a])
    db = np.stack([c.center / np.linalg.norm(c.center) for c in b])
    return np.rad2deg(np.arccos(np.clip(da @ db.T, -1.0, 1.0)))


# ----------------------------------------------------------------------------- evaluation


def evaluate_texture(
    textured_mesh: Mesh,
    ground_truth: Mesh | Callable[[np.ndarray], np.ndarray],
    cameras: Sequence[Camera],
) -> dict:
    """Render a textured result and its ground truth from ``cameras`` and score them.

    Parameters
    ----------
    textured_mesh : Mesh
        The result; must carry a texture (UVs, images, face materials).
    ground_truth : Mesh or callable
        A textured mesh of the same object in the same unit frame (rendered with its own
        geometry), or a solid texture ``points (N, 3) float64 unit frame -> (N, 3) float32 sRGB
        in [0, 1]`` evaluated on the result's own visible surface points.
    cameras : list of Camera
        Evaluation views, typically :func:`held_out_cameras`; one image size.

    Returns
    -------
    dict
        ``psnr``, ``ssim`` (pooled over all views, masked), ``psnr_per_view``,
        ``ssim_per_view`` (lists of float), ``result`` and ``truth`` ``(n, H, W, 3) uint8 sRGB``
        (black background), ``mask`` ``(n, H, W) bool`` (pixels where either render shows the
        surface: a pixel only one of them covers is compared against black), ``face_id``
        ``(n, H, W) int32`` of the result.
    """
    from .render import render_gbuffers, surface_points

    if not isinstance(textured_mesh, Mesh) or not textured_mesh.has_texture:
        raise InputError(f"evaluate_texture needs a textured result mesh, got {getattr(textured_mesh, 'source', type(textured_mesh).__name__)!r} without texture")
    if not cameras:
        raise InputError("evaluate_texture needs at least one camera")
    gb = render_gbuffers(textured_mesh, list(cameras), albedo="texture")
    result = gb.albedo
    if isinstance(ground_truth, Mesh):
        if not ground_truth.has_texture:
            raise InputError(f"ground-truth mesh {ground_truth.source!r} has no texture")
        gt = render_gbuffers(ground_truth, list(cameras), albedo="texture")
        truth, mask = gt.albedo, gb.mask | gt.mask
    elif callable(ground_truth):
        truth = np.zeros_like(result)
        for k in range(gb.n_views):
            m = gb.mask[k]
            if m.any():
                pts = surface_points(textured_mesh, gb.face_id[k], gb.bary[k])[m]
                vals = np.asarray(ground_truth(pts), dtype=np.float64)
                if vals.shape != (int(m.sum()), 3):
                    raise InputError(f"ground-truth albedo returned shape {vals.shape} for {int(m.sum())} points, expected (N, 3)")
                truth[k][m] = np.clip(np.round(vals * 255.0), 0, 255).astype(np.uint8)
        mask = gb.mask
    else:
        raise InputError(f"ground_truth must be a textured Mesh or an albedo callable, got {type(ground_truth).__name__}")
    if not mask.any():
        raise InputError("evaluate_texture: the mesh is not visible from any camera")
    per_psnr = [masked_psnr(result[k], truth[k], mask[k]) if mask[k].any() else float("nan") for k in range(len(mask))]
    per_ssim = [masked_ssim(result[k], truth[k], mask[k]) if mask[k].any() else float("nan") for k in range(len(mask))]
    return {
        "psnr": masked_psnr(result, truth, mask),
        "ssim": masked_ssim(result, truth, mask),
        "psnr_per_view": per_psnr,
        "ssim_per_view": per_ssim,
        "result": result,
        "truth": truth,
        "mask": mask,
        "face_id": gb.face_id,
    }


# ----------------------------------------------------------------------------- timing


def _rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (ru_maxrss: KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


class StageTimer:
    """Wall time and peak memory of named stages.

    ``with timer.stage("render"): ...`` records, per stage name (repeated names accumulate):

    * ``seconds``: wall time (``time.perf_counter``), summed over calls;
    * ``peak_rss_mb``: the process's peak RSS (``ru_maxrss``) when the stage ended. It is a
      lifetime high-water mark, so it never decreases from one stage to the next; a stage that
      raises it is the one that needed the memory;
    * ``peak_traced_mb``: the peak of Python/numpy allocations traced by :mod:`tracemalloc`
      during the stage above what was allocated when it began (numpy reports its buffers to
      tracemalloc; native libraries such as OpenGL or torch do not). Max over calls; ``None``
      when ``trace_memory=False``.
    * ``calls``.

    Stages may nest; an outer stage's traced peak includes its inner stages'. Tracing slows
    allocation-heavy Python code, hence ``trace_memory`` to turn it off. If this timer starts
    tracemalloc it stops it when its outermost stage ends.
    """

    def __init__(self, trace_memory: bool = True) -> None:
        self.trace_memory = trace_memory
        self._stats: dict[str, dict] = {}
        self._active: list[list] = []  # [name, start_traced, max_peak_seen]
        self._started_tracing = False

    def _entry(self, name: str) -> dict:
        return self._stats.setdefault(name, {"seconds": 0.0, "peak_rss_mb": 0.0, "peak_traced_mb": None, "calls": 0})

    def _peak_so_far(self) -> int:
        return tracemalloc.get_traced_memory()[1] if tracemalloc.is_tracing() else 0

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        if not isinstance(name, str) or not name:
            raise InputError(f"stage name must be a non-empty string, got {name!r}")
        if self.trace_memory and not tracemalloc.is_tracing():
            tracemalloc.start()
            self._started_tracing = True
        if self.trace_memory:
            peak = self._peak_so_far()
            for frame in self._active:
                frame[2] = max(frame[2], peak)
            tracemalloc.reset_peak()
            cur = tracemalloc.get_traced_memory()[0]
        else:
            cur = 0
        frame = [name, cur, cur]
        self._active.append(frame)
        s = self._entry(name)  # first-entered order
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            if self.trace_memory and tracemalloc.is_tracing():
                peak = self._peak_so_far()
                for f in self._active:
                    f[2] = max(f[2], peak)
            self._active.pop()
            traced = (frame[2] - frame[1]) / 2**20 if self.trace_memory else None
            s["seconds"] += dt
            s["peak_rss_mb"] = max(s["peak_rss_mb"], _rss_mb())
            if traced is not None:
                s["peak_traced_mb"] = traced if s["peak_traced_mb"] is None else max(s["peak_traced_mb"], traced)
            s["calls"] += 1
            if not self._active and self._started_tracing:
                tracemalloc.stop()
                self._started_tracing = False

    def record(self, name: str, seconds: float, peak_rss_mb: float | None = None, peak_traced_mb: float | None = None) -> None:
        """Add a stage measured elsewhere (another process, a Prefect task's result)."""
        s = self._entry(name)
        s["seconds"] += float(seconds)
        if peak_rss_mb is not None:
            s["peak_rss_mb"] = max(s["peak_rss_mb"], float(peak_rss_mb))
        if peak_traced_mb is not None:
            s["peak_traced_mb"] = float(peak_traced_mb) if s["peak_traced_mb"] is None else max(s["peak_traced_mb"], float(peak_traced_mb))
        s["calls"] += 1

    @property
    def total_seconds(self) -> float:
        """Seconds summed over all stage names (a nested stage is also counted in its outer stage)."""
        return float(sum(s["seconds"] for s in self._stats.values()))

    def as_dict(self) -> dict[str, dict]:
        """``{stage: {"seconds", "peak_rss_mb", "peak_traced_mb", "calls"}}`` in first-run order."""
        return {k: dict(v) for k, v in self._stats.items()}
