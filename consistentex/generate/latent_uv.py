"""Latent UV mapping (paper Sec. 3.1, phase 2): views' latents <-> one latent texture per set.

Every latent pixel of a view stands for a ``f x f`` block of image pixels (``f`` = the VAE's
scale factor, 8 for Stable Diffusion). It is tied to the surface point seen at its block's
centre pixel (the G-buffers' face id and barycentrics there), that point's UV in the atlas, and
the texel of an ``S x S`` latent texture that UV falls in (nearest texel). A latent pixel whose
block centre sees background is not mapped and keeps its own value.

* :func:`aggregate_latents`: texel = weighted mean of the latent pixels of all views of its set
  that fall in it, weight ``|cos(normal, view ray)| ** exponent``;
* :func:`map_back`: every mapped latent pixel takes its texel's value (a gather, so exact);
* :func:`sync_latents`: both, the phase-2 step; afterwards any two latent pixels of one set that
  share a texel are equal (:func:`sync_residual` = 0 up to float rounding).

Candidates come in *sets* (``groups``): each set has its own latent texture, so the
``candidates_per_pose`` sets of the rig are each consistent within and differ between them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..cameras import Camera
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers


@dataclass(frozen=True, eq=False)
class LatentUVMap:
    """The map between the latent pixels of ``n`` views and ``G`` latent textures of ``S x S``.

    Attributes
    ----------
    latent_shape : (n, h, w)
        Views and latent size (``h = H / factor``).
    factor : int
        Image pixels per latent pixel along each axis.
    texture_size : int
        ``S``, side of each latent texture in texels.
    n_groups : int
        ``G``, number of latent textures (candidate sets).
    groups : (n,) int64
        Set of each view.
    pixel : (m,) int64
        Flat index ``(view * h + y) * w + x`` of every mapped (foreground) latent pixel.
    texel : (m,) int64
        Flat index ``(group * S + row) * S + col`` of its texel (row 0 = top of the texture,
        ``v = 1``).
    weight : (m,) float32
        Its aggregation weight, ``max(|cos|, 1e-3) ** exponent``.
    foreground : (n, h, w) bool
        Which latent pixels are mapped.
    """

    latent_shape: tuple[int, int, int]
    factor: int
    texture_size: int
    n_groups: int
    groups: np.ndarray
    pixel: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    foreground: np.ndarray
    _torch: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_texels(self) -> int:
        return self.n_groups * self.texture_size * self.texture_size

    def duplicate_fraction(self) -> float:
        """Fraction of mapped latent pixels that share their texel with another latent pixel of
        the same view (those pixels get the same initial noise: a texture finer than the views
        keeps it low)."""
        if len(self.pixel) == 0:
            return 0.0
        view = self.pixel // (self.latent_shape[1] * self.latent_shape[2])
        key = view * self.n_texels + self.texel
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        return float(np.mean(cnt[inv] > 1))

    def shared_fraction(self) -> float:
        """Fraction of mapped latent pixels whose texel is also hit by another view of the set
        (where phase 2 ties views together)."""
        if len(self.pixel) == 0:
            return 0.0
        view = self.pixel // (self.latent_shape[1] * self.latent_shape[2])
        pairs = np.unique(np.stack([self.texel, view], 1), axis=0)
        views_per_texel = np.bincount(pairs[:, 0], minlength=self.n_texels)
        return float(np.mean(views_per_texel[self.texel] > 1))

    def tensors(self, device) -> tuple:
        """``(pixel, texel, weight)`` as torch tensors on ``device`` (int64, int64, float32), cached."""
        import torch

        key = str(device)
        if key not in self._torch:
            self._torch[key] = (torch.from_numpy(self.pixel).to(device), torch.from_numpy(self.texel).to(device),
                                torch.from_numpy(self.weight).to(device))
        return self._torch[key]


def latent_uv_map(mesh: Mesh, uv: np.ndarray, uv_faces: np.ndarray, gbuffers: GBuffers, cameras: list[Camera],
                  factor: int = 8, texture_size: int | None = None, texture_scale: float = 1.5,
                  exponent: float = 4.0, groups: np.ndarray | None = None) -> LatentUVMap:
    """Tie the latent pixels of every view to texels of a latent texture through the UVs.

    Parameters
    ----------
    mesh : the mesh the G-buffers were rendered from (unit frame)
    uv : (V', 2) float UVs in [0, 1], OpenGL convention (``v = 0`` at the bottom)
    uv_faces : (F, 3) int indices into ``uv`` of each face of ``mesh`` (same face order), e.g.
        ``atlas.uv`` and ``atlas.faces`` of :func:`consistentex.bake.atlas.uv_atlas`
    gbuffers : G-buffers of the ``n`` views, ``H x W`` with ``H``, ``W`` multiples of ``factor``
    cameras : the ``n`` cameras (unit frame)
    factor : image pixels per latent pixel (the VAE's scale factor)
    texture_size : side ``S`` of the latent texture; None = ``ceil(texture_scale * max(h, w))``
    texture_scale : see ``texture_size``
    exponent : weight exponent of ``|cos(normal, view ray)|``
    groups : (n,) int set of each view (default: one set); sets are numbered 0 .. G-1

    Raises
    ------
    InputError
        Sizes that do not divide by ``factor``, mismatched view counts, bad UV arrays or groups.
    """
    n, H, W = gbuffers.face_id.shape
    if len(cameras) != n:
        raise InputError(f"latent UV map: {len(cameras)} cameras for {n} G-buffer views; expected one camera per view")
    if not isinstance(factor, (int, np.integer)) or factor < 1 or H % factor or W % factor:
        raise InputError(f"latent UV map: view size {W}x{H} must be a multiple of the VAE factor {factor!r} "
                         "(set rig.width/rig.height to multiples of 8)")
    uv = np.asarray(uv, dtype=np.float64)
    uv_faces = np.asarray(uv_faces)
    if uv.ndim != 2 or uv.shape[1] != 2 or uv_faces.shape != (mesh.n_faces, 3):
        raise InputError(f"latent UV map: expected uv (V, 2) and uv_faces ({mesh.n_faces}, 3), got {uv.shape} and {uv_faces.shape}")
    h, w = H // factor, W // factor
    S = int(np.ceil(texture_scale * max(h, w))) if texture_size is None else int(texture_size)
    if S < 1:
        raise InputError(f"latent UV map: texture size must be >= 1 texel, got {S}")
    g = np.zeros(n, np.int64) if groups is None else np.asarray(groups, dtype=np.int64).reshape(-1)
    if g.shape != (n,) or (n and g.min() < 0):
        raise InputError(f"latent UV map: groups must be ({n},) integers >= 0, got shape {g.shape}")
    G = int(g.max()) + 1 if n else 1
    ys = factor * np.arange(h) + factor // 2
    xs = factor * np.arange(w) + factor // 2
    fid = gbuffers.face_id[:, ys][:, :, xs]  # (n, h, w)
    bary = gbuffers.bary[:, ys][:, :, xs].astype(np.float64)
    nrm = gbuffers.normal[:, ys][:, :, xs].astype(np.float64)
    fg = fid >= 0
    vi, yi, xi = np.nonzero(fg)
    f = fid[vi, yi, xi]
    b = bary[vi, yi, xi]
    p_uv = np.einsum("mk,mkc->mc", b, uv[uv_faces[f]])
    pts = np.einsum("mk,mkc->mc", b, mesh.unit_vertices[mesh.faces[f]])
    centers = np.stack([c.center for c in cameras])
    ray = centers[vi] - pts
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    cos = np.abs(np.einsum("mc,mc->m", nrm[vi, yi, xi], ray))  # |cos|: faces wound either way
    weight = (np.maximum(cos, 1e-3) ** float(exponent)).astype(np.float32)
    col = np.clip(np.floor(p_uv[:, 0] * S), 0, S - 1).astype(np.int64)
    row = np.clip(np.floor((1.0 - p_uv[:, 1]) * S), 0, S - 1).astype(np.int64)
    texel = (g[vi] * S + row) * S + col
    pixel = (vi.astype(np.int64) * h + yi) * w + xi
    return LatentUVMap((n, h, w), int(factor), S, G, g, pixel, texel, weight, fg)


def _flat(latents, uvmap: LatentUVMap):
    n, h, w = uvmap.latent_shape
    if tuple(latents.shape[:1]) + tuple(latents.shape[2:]) != (n, h, w):
        raise InputError(f"latents of shape {tuple(latents.shape)} do not match the latent UV map's "
                         f"(n, C, h, w) = ({n}, C, {h}, {w})")
    C = latents.shape[1]
    return latents.permute(0, 2, 3, 1).reshape(n * h * w, C)


def aggregate_latents(latents, uvmap: LatentUVMap):
    """Latent textures from the views' latents: every texel the weighted mean of the latent
    pixels that fall in it (accumulated in float32).

    Parameters
    ----------
    latents : (n, C, h, w) torch tensor
    uvmap : the map of these views

    Returns
    -------
    texture : (G * S * S, C) float32 tensor (texel index as in ``LatentUVMap.texel``; 0 where no
        latent pixel falls)
    weight : (G * S * S,) float32 tensor, the summed weights (0 = texel seen by no view)
    """
    import torch

    flat = _flat(latents, uvmap).float()
    pixel, texel, weight = uvmap.tensors(latents.device)
    num = torch.zeros(uvmap.n_texels, flat.shape[1], dtype=torch.float32, device=latents.device)
    den = torch.zeros(uvmap.n_texels, dtype=torch.float32, device=latents.device)
    num.index_add_(0, texel, flat[pixel] * weight[:, None])
    den.index_add_(0, texel, weight)
    return num / den.clamp_min(1e-30)[:, None], den


def map_back(texture, uvmap: LatentUVMap, latents):
    """The views' latents with every mapped latent pixel replaced by its texel's value
    (background latent pixels unchanged). ``texture``: (G * S * S, C); ``latents``: (n, C, h, w).
    Returns a new (n, C, h, w) tensor of ``latents``' dtype."""
    n, h, w = uvmap.latent_shape
    flat = _flat(latents, uvmap).clone()
    pixel, texel, _ = uvmap.tensors(latents.device)
    flat[pixel] = texture[texel].to(flat.dtype)
    return flat.reshape(n, h, w, -1).permute(0, 3, 1, 2).contiguous()


def sync_latents(latents, uvmap: LatentUVMap):
    """One latent UV mapping step: :func:`aggregate_latents` then :func:`map_back`."""
    return map_back(aggregate_latents(latents, uvmap)[0], uvmap, latents)


def sync_residual(latents, uvmap: LatentUVMap) -> float:
    """Largest ``|latent pixel - its texel's weighted mean|`` over all mapped latent pixels and
    channels: 0 (up to float rounding) exactly when latent pixels that share a texel agree."""
    if len(uvmap.pixel) == 0:
        return 0.0
    tex, _ = aggregate_latents(latents, uvmap)
    pixel, texel, _ = uvmap.tensors(latents.device)
    return float((_flat(latents, uvmap).float()[pixel] - tex[texel]).abs().max())


def initial_latents(uvmap: LatentUVMap, channels: int, seed: int = 0, mode: str = "noise_texture"):
    """Phase 1's starting point: standard-normal latents (n, C, h, w) float32 on the CPU.

    ``mode="noise_texture"``: one Gaussian latent texture per set, seen by every view through
    the map (each mapped latent pixel is one texel's sample, so every view's noise is still
    N(0, 1) per pixel, and views of a set agree where they see the same texel); background latent
    pixels get the view's own noise. ``mode="independent"``: i.i.d. noise per view.
    Bit-for-bit reproducible: the generators are seeded from ``(seed, set)`` and ``(seed, view)``.
    """
    import torch

    if mode not in ("noise_texture", "independent"):
        raise InputError(f"phase 1 mode must be 'noise_texture' or 'independent', got {mode!r}")
    n, h, w = uvmap.latent_shape

    def gen(*key) -> "torch.Generator":
        s = int(np.random.SeedSequence([int(seed), *key]).generate_state(1, dtype=np.uint64)[0] >> 1)
        return torch.Generator("cpu").manual_seed(s)

    z = torch.stack([torch.randn(channels, h, w, generator=gen(1, v)) for v in range(n)]) if n else \
        torch.zeros(0, channels, h, w)
    if mode == "noise_texture" and n:
        S2 = uvmap.texture_size ** 2
        tex = torch.cat([torch.randn(S2, channels, generator=gen(2, k)) for k in range(uvmap.n_groups)])
        z = map_back(tex, uvmap, z)
    return z
