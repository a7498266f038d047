"""SIFT Flow: dense correspondence between two images (Liu, Yuen, Torralba, PAMI 2011).

The flow ``w(p) = (u(p), v(p))`` minimizes the paper's energy (Eq. 3)::

    E(w) = sum_p min(|s1(p) - s2(p + w(p))|_1, t)                      data (truncated L1)
         + sum_p eta * (|u(p)| + |v(p)|)                                small displacement
         + sum_(p,q) min(alpha |u(p) - u(q)|, d) + min(alpha |v(p) - v(q)|, d)   smoothness

over integer flows, by dual-layer loopy belief propagation (a u-layer and a v-layer of nodes
per pixel, coupled through the data term) on a coarse-to-fine pyramid of SIFT images, followed
by a sub-pixel refinement.

Units. Descriptors are 128-D ``uint8`` (``dense_sift``); the energy measures them in units of
``uint8 / 255``. The released code feeds ``im2double`` SIFT images to a matcher that works in
``0..255`` units with ``alpha = 2*255, d = 40*255, gamma = 0.005*255``; dividing every term by
255 gives this module's defaults ``alpha = 2, d = 40, eta = 0.005``: the same energy up to a
constant factor, so the same minimizer.

What follows the released code (``SIFTflowc2f.m``, ``BPFlow.cpp``):

- pyramid of SIFT images (5x5 Gaussian of sigma 0.67, then half size), ``n_levels = 4``;
- top level: search window ``+-top_wsize`` (10) around 0; lower levels: ``+-wsize`` (2) around
  the bicubically upsampled, doubled, rounded coarser flow;
- ``eta`` is multiplied by ``2**level`` (a coarse pixel spans ``2**level`` fine pixels);
- data truncation ``t`` defaults to the median of all window costs of the level, the value the
  released code gives to matches that fall outside the target image;
- message schedule ``BP_S``: iteration ``c`` updates plane ``c % 2``, forward sweeps (messages to
  the right and down) when ``c % 4 < 2`` else backward, and the plane's message to the other
  plane when ``c % 8 < 4``; messages are distance transforms of truncated L1 (O(window)).

What differs (measured in ``benchmarks/bench_sift_flow.py``, see its JSON):

- descriptors (``dense_sift``): computed on a log-domain high-pass of the image
  (``illumination_sigma`` = 8 px), which removes smooth gain fields and turns tone curves into a
  scale; and normalized by ``|v| + eps`` with ``eps`` a contrast floor at ``noise_floor`` times
  the descriptor norm of the image's own estimated noise (robust MAD of a Laplacian, at least the
  uint8 quantization noise, scaled by the log's derivative in dark regions) instead of the fixed
  0.01, so noise and near-flat regions give weak descriptors instead of full-strength random ones;
- BP iterations: ``n_top_iterations`` (40) at the top, then ``min(n_top_iterations,
  n_iterations * 2**level)`` (8 at full resolution, 16, 32, ...: coarse levels are 4x cheaper
  per level and converge; the warm-started finest level only polishes). ``iteration_schedule=
  "original"`` gives the released ``linspace(n_iterations, 0.6 n_iterations)``;
- the refinement ends with a quadratic (membrane) step, ``_smooth_fill``: the Gauss-Newton
  model of the descriptor data term, soft-thresholded (``fill_confidence_floor``) and
  down-weighted where the match residual is large (``fill_residual_scale``), plus
  ``fill_smoothness * |grad f|^2``. Textured pixels keep their SIFT Flow match (along an edge
  only the normal component), flat or unreliable regions get the smooth interpolation of the
  reliable flow around them instead of truncated L1's piecewise-constant drift;
- a forward sweep is done as a horizontal pass (rows in parallel) then a vertical pass (column
  strips in parallel) instead of one raster scan; same messages, slightly different order;
- the released code's extra in-level "hierarchy" of BP (messages initialized on 2x2 blocks) is
  not implemented; both dual messages are initialized from the data term before the first sweep;
- the final labels are the joint argmin of the (u, v) pair belief at each pixel (the released
  code takes the argmin of each plane's belief separately);
- ``bp_finest_level = 1``: BP stops at half resolution; its flow, interpolated to full
  resolution, starts the sub-pixel refinement there (the finest level's BP is most of the cost;
  same accuracy on known warps, see the config field);
- a sub-pixel refinement (not in the original): Gauss-Newton on the descriptor images around the
  integer solution, normal equations pooled over a small window, at most ``subpixel_max_shift``
  away from the integer flow.

Convention: ``flow[y, x] = (dx, dy)``: source pixel ``(x, y)`` matches target pixel
``(x + dx, y + dy)``.

Known limitations (measured in ``benchmarks/bench_sift_flow.py``): flat regions carry no
information, so their flow is an interpolation (exact only for flows that are harmonic there;
extrapolation into flat corners is the largest remaining error); the quadratic smoothness of the
final step assumes a smooth flow and blurs motion discontinuities inside flat regions; on clean
pairs DeepFlow remains more accurate (integer BP plus a 1-px Gauss-Newton step on 3-px-cell
descriptors is coarser than a variational method on intensities); heavy noise on dark regions
(rocket's night sky) still gives wrong but confident matches there.
"""

from __future__ import annotations

import time
from typing import Literal

import cv2
import numpy as np
from numba import get_num_threads, njit, prange
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from consistentex.align.dense_sift import dense_sift
from consistentex.errors import InputError
from consistentex.align.config import SiftFlowConfig  # noqa: F401  (defined in the light config module)

__all__ = ["SiftFlowConfig", "sift_flow", "sift_flow_energy", "fill_outside"]


# ---------------------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------------------


@njit(parallel=True, cache=True)
def _data_cost(s1, s2, cu, cv, ru, rv, active):
    """Raw L1 costs (H, W, Lv, Lu) float32 in uint8/255 units; -1 where the match leaves s2."""
    H, W, C = s1.shape
    H2, W2 = s2.shape[0], s2.shape[1]
    Lu, Lv = 2 * ru + 1, 2 * rv + 1
    D = np.zeros((H, W, Lv, Lu), dtype=np.float32)
    inv = np.float32(1.0 / 255.0)
    for y in prange(H):
        for x in range(W):
            if not active[y, x]:
                continue
            a = s1[y, x].astype(np.int16)  # widened once per pixel, not once per label
            for j in range(Lv):
                yy = y + cv[y, x] + j - rv
                for i in range(Lu):
                    xx = x + cu[y, x] + i - ru
                    if yy < 0 or yy >= H2 or xx < 0 or xx >= W2:
                        D[y, x, j, i] = -1.0
                        continue
                    b = s2[yy, xx]
                    acc = np.int32(0)
                    for c in range(C):
                        acc += abs(a[c] - np.int16(b[c]))
                    D[y, x, j, i] = acc * inv
    return D


@njit(parallel=True, cache=True)
def _truncate(D, t, active):
    H, W, Lv, Lu = D.shape
    for y in prange(H):
        for x in range(W):
            if not active[y, x]:
                continue
            for j in range(Lv):
                for i in range(Lu):
                    v = D[y, x, j, i]
                    if v < 0 or v > t:
                        D[y, x, j, i] = t


@njit(cache=True, fastmath=True)
def _send(h, r, c_src, c_dst, s, d, out):
    """Min-sum message through truncated L1 ``min(s |a - b|, d)`` (distance transform, O(L)).

    ``h`` (L,) is the sender's cost over its labels ``c_src - r .. c_src + r`` (overwritten);
    ``out`` (L,) receives the message over the receiver's labels ``c_dst - r .. c_dst + r``.
    """
    L = h.shape[0]
    mn = h[0]
    for l in range(1, L):
        if h[l] < mn:
            mn = h[l]
    for l in range(1, L):
        if h[l - 1] + s < h[l]:
            h[l] = h[l - 1] + s
    for l in range(L - 2, -1, -1):
        if h[l + 1] + s < h[l]:
            h[l] = h[l + 1] + s
    cap = mn + d
    shift = c_dst - c_src
    omin = np.inf
    for l in range(L):
        i = l + shift
        if i < 0:
            v = h[0] - s * i
        elif i >= L:
            v = h[L - 1] + s * (i - L + 1)
        else:
            v = h[i]
        if v > cap:
            v = cap
        out[l] = v
        if v < omin:
            omin = v
    for l in range(L):
        out[l] -= omin


@njit(parallel=True, cache=True, fastmath=True)
def _pass_h(M, U, c, active, r, s, d, forward, n_blocks):
    """One horizontal sweep of one plane: blocks of rows in parallel, sequential along x.

    ``M`` (H, W, 4, L): incoming messages from the left, right, top, bottom neighbour;
    ``U`` (H, W, L): the plane's unary (small-displacement term + message from the dual node).
    Within a block the rows advance together, one column at a time: each row is a serial
    chain, so interleaving independent rows hides the chain's latency (same messages, same
    order per row, as a row-by-row loop).
    """
    H, W, L = U.shape
    excl = 1 if forward else 0  # do not echo back the message that came from the receiver
    dst = 0 if forward else 1
    height = (H + n_blocks - 1) // n_blocks
    for b in prange(n_blocks):
        y0 = b * height
        y1e = min(H, y0 + height)
        h = np.empty(L, dtype=np.float32)
        for t in range(W - 1):
            if forward:
                x, x1 = t, t + 1
            else:
                x, x1 = W - 1 - t, W - 2 - t
            for y in range(y0, y1e):
                if not (active[y, x] and active[y, x1]):
                    continue
                for l in range(L):
                    h[l] = U[y, x, l] + M[y, x, 0, l] + M[y, x, 1, l] + M[y, x, 2, l] + M[y, x, 3, l] - M[y, x, excl, l]
                _send(h, r, c[y, x], c[y, x1], s, d, M[y, x1, dst])


@njit(parallel=True, cache=True, fastmath=True)
def _pass_v(M, U, c, active, r, s, d, forward, n_strips):
    """One vertical sweep of one plane: column strips in parallel, sequential along y."""
    H, W, L = U.shape
    excl = 3 if forward else 2
    dst = 2 if forward else 3
    width = (W + n_strips - 1) // n_strips
    for b in prange(n_strips):
        x0 = b * width
        x1e = min(W, x0 + width)
        h = np.empty(L, dtype=np.float32)
        for t in range(H - 1):
            if forward:
                y, y1 = t, t + 1
            else:
                y, y1 = H - 1 - t, H - 2 - t
            for x in range(x0, x1e):
                if not (active[y, x] and active[y1, x]):
                    continue
                for l in range(L):
                    h[l] = U[y, x, l] + M[y, x, 0, l] + M[y, x, 1, l] + M[y, x, 2, l] + M[y, x, 3, l] - M[y, x, excl, l]
                _send(h, r, c[y, x], c[y1, x], s, d, M[y1, x, dst])


@njit(parallel=True, cache=True, fastmath=True)
def _dual_update(D, R, M, R_dst, U_dst, active, from_u):
    """Message between the two nodes of a pixel, through the data term (O(Lu * Lv)).

    ``from_u``: u-node -> v-node, ``m[j] = min_i D[p, j, i] + Ru[p, i] + sum_k Mu[p, k, i]``;
    otherwise v-node -> u-node with the axes swapped. Writes ``U_dst = R_dst + m - min m``.
    """
    H, W, Lv, Lu = D.shape
    for y in prange(H):
        b = np.empty(max(Lu, Lv), dtype=np.float32)
        m = np.empty(max(Lu, Lv), dtype=np.float32)
        for x in range(W):
            if not active[y, x]:
                continue
            if from_u:
                for i in range(Lu):
                    b[i] = R[y, x, i] + M[y, x, 0, i] + M[y, x, 1, i] + M[y, x, 2, i] + M[y, x, 3, i]
                omin = np.inf
                for j in range(Lv):
                    mm = np.inf
                    for i in range(Lu):
                        mm = min(mm, D[y, x, j, i] + b[i])
                    m[j] = mm
                    omin = min(omin, mm)
                for j in range(Lv):
                    U_dst[y, x, j] = R_dst[y, x, j] + m[j] - omin
            else:
                for j in range(Lv):
                    b[j] = R[y, x, j] + M[y, x, 0, j] + M[y, x, 1, j] + M[y, x, 2, j] + M[y, x, 3, j]
                for i in range(Lu):
                    m[i] = np.inf
                for j in range(Lv):
                    bj = b[j]
                    for i in range(Lu):
                        m[i] = min(m[i], D[y, x, j, i] + bj)
                omin = np.inf
                for i in range(Lu):
                    omin = min(omin, m[i])
                for i in range(Lu):
                    U_dst[y, x, i] = R_dst[y, x, i] + m[i] - omin


@njit(parallel=True, cache=True, fastmath=True)
def _decode(D, Ru, Rv, Mu, Mv, active):
    """Joint argmin of the pair belief ``D + Bu + Bv`` at each pixel -> (label_u, label_v)."""
    H, W, Lv, Lu = D.shape
    lab_u = np.zeros((H, W), dtype=np.int32)
    lab_v = np.zeros((H, W), dtype=np.int32)
    for y in prange(H):
        bu = np.empty(Lu, dtype=np.float32)
        bv = np.empty(Lv, dtype=np.float32)
        for x in range(W):
            if not active[y, x]:
                lab_u[y, x] = Lu // 2
                lab_v[y, x] = Lv // 2
                continue
            for i in range(Lu):
                bu[i] = Ru[y, x, i] + Mu[y, x, 0, i] + Mu[y, x, 1, i] + Mu[y, x, 2, i] + Mu[y, x, 3, i]
            for j in range(Lv):
                bv[j] = Rv[y, x, j] + Mv[y, x, 0, j] + Mv[y, x, 1, j] + Mv[y, x, 2, j] + Mv[y, x, 3, j]
            best = np.inf
            bi, bj = 0, 0
            for j in range(Lv):
                for i in range(Lu):
                    v = D[y, x, j, i] + bu[i] + bv[j]
                    if v < best:
                        best = v
                        bi, bj = i, j
            lab_u[y, x] = bi
            lab_v[y, x] = bj
    return lab_u, lab_v


@njit(cache=True)
def _energy(D, Ru, Rv, cu, cv, lab_u, lab_v, active, s, d):
    H, W, Lv, Lu = D.shape
    ru, rv = (Lu - 1) // 2, (Lv - 1) // 2
    e = 0.0
    for y in range(H):
        for x in range(W):
            if not active[y, x]:
                continue
            i, j = lab_u[y, x], lab_v[y, x]
            e += D[y, x, j, i] + Ru[y, x, i] + Rv[y, x, j]
            u = cu[y, x] + i - ru
            v = cv[y, x] + j - rv
            if x + 1 < W and active[y, x + 1]:
                u1 = cu[y, x + 1] + lab_u[y, x + 1] - ru
                v1 = cv[y, x + 1] + lab_v[y, x + 1] - rv
                e += min(s * abs(u - u1), d) + min(s * abs(v - v1), d)
            if y + 1 < H and active[y + 1, x]:
                u1 = cu[y + 1, x] + lab_u[y + 1, x] - ru
                v1 = cv[y + 1, x] + lab_v[y + 1, x] - rv
                e += min(s * abs(u - u1), d) + min(s * abs(v - v1), d)
    return e


@njit(parallel=True, cache=True, fastmath=True)
def _gauss_newton_terms(s1, s2, fu, fv, active):
    """Per-pixel normal-equation terms (H, W, 7) = (gx gx, gx gy, gy gy, gx r, gy r, r r, e)
    with ``e = |s2(p + f)|^2 + |s1(p)|^2`` (for the normalized residual of ``_smooth_fill``).

    ``r = s2(p + f) - s1(p)`` with ``s2`` bilinearly interpolated (clamped at the border) and
    ``g`` the exact gradient of that interpolant, summed over the 128 channels (uint8/255 units).
    """
    H, W, C = s1.shape
    H2, W2 = s2.shape[0], s2.shape[1]
    out = np.zeros((H, W, 7), dtype=np.float32)
    for y in prange(H):
        for x in range(W):
            if not active[y, x]:
                continue
            px = min(max(x + fu[y, x], 0.0), W2 - 1.0)
            py = min(max(y + fv[y, x], 0.0), H2 - 1.0)
            x0 = min(int(px), W2 - 2) if W2 > 1 else 0
            y0 = min(int(py), H2 - 2) if H2 > 1 else 0
            x1 = min(x0 + 1, W2 - 1)
            y1 = min(y0 + 1, H2 - 1)
            ax = px - x0
            ay = py - y0
            a00, a01, a10, a11 = 0.0, 0.0, 0.0, 0.0
            b0, b1 = 0.0, 0.0
            rr, ee = 0.0, 0.0
            for c in range(C):
                c00 = np.float32(s2[y0, x0, c])
                c10 = np.float32(s2[y0, x1, c])
                c01 = np.float32(s2[y1, x0, c])
                c11 = np.float32(s2[y1, x1, c])
                top = c00 + ax * (c10 - c00)
                bot = c01 + ax * (c11 - c01)
                val = top + ay * (bot - top)
                gx = (c10 - c00) + ay * ((c11 - c01) - (c10 - c00))
                gy = bot - top
                r = val - np.float32(s1[y, x, c])
                a00 += gx * gx
                a01 += gx * gy
                a11 += gy * gy
                b0 += gx * r
                b1 += gy * r
                rr += r * r
                ee += val * val + np.float32(s1[y, x, c]) * np.float32(s1[y, x, c])
            k = np.float32(1.0 / (255.0 * 255.0))
            out[y, x, 5] = rr * k
            out[y, x, 6] = ee * k
            out[y, x, 0] = a00 * k
            out[y, x, 1] = a01 * k
            out[y, x, 2] = a11 * k
            out[y, x, 3] = b0 * k
            out[y, x, 4] = b1 * k
    return out


@njit(parallel=True, cache=True, fastmath=True)
def _smooth_sweep(fu, fv, a, b, c, gu, gv, active, lam, color):
    """One red-black Gauss-Seidel half-sweep of the quadratic refinement (see ``_smooth_fill``):
    per pixel, the 2x2 system ``(A_p + lam n_p I) f_p = A_p f0_p + lam sum_q f_q``."""
    H, W = fu.shape
    for y in prange(H):
        for x in range((y + color) % 2, W, 2):
            if not active[y, x]:
                continue
            n = 0
            su = np.float32(0.0)
            sv = np.float32(0.0)
            if x > 0 and active[y, x - 1]:
                n += 1
                su += fu[y, x - 1]
                sv += fv[y, x - 1]
            if x + 1 < W and active[y, x + 1]:
                n += 1
                su += fu[y, x + 1]
                sv += fv[y, x + 1]
            if y > 0 and active[y - 1, x]:
                n += 1
                su += fu[y - 1, x]
                sv += fv[y - 1, x]
            if y + 1 < H and active[y + 1, x]:
                n += 1
                su += fu[y + 1, x]
                sv += fv[y + 1, x]
            m00 = a[y, x] + lam * n
            m11 = c[y, x] + lam * n
            m01 = b[y, x]
            r0 = gu[y, x] + lam * su
            r1 = gv[y, x] + lam * sv
            det = m00 * m11 - m01 * m01
            if det <= 1e-12:
                continue
            fu[y, x] = (m11 * r0 - m01 * r1) / det
            fv[y, x] = (m00 * r1 - m01 * r0) / det


# ---------------------------------------------------------------------------------------------
# the solver on one level
# ---------------------------------------------------------------------------------------------


_ROWS_PER_BLOCK = 4


def _range_term(c: np.ndarray, r: int, eta: float) -> np.ndarray:
    labels = np.arange(-r, r + 1, dtype=np.float32)
    return (np.float32(eta) * np.abs(c[:, :, None].astype(np.float32) + labels)).astype(np.float32)


def _dual_layer_bp(
    D: np.ndarray,
    Ru: np.ndarray,
    Rv: np.ndarray,
    cu: np.ndarray,
    cv: np.ndarray,
    active: np.ndarray,
    alpha: float,
    d: float,
    n_iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Dual-layer min-sum BP on one level.

    Parameters
    ----------
    D : (H, W, Lv, Lu) float32 data cost of label pair (v index j, u index i).
    Ru, Rv : (H, W, Lu), (H, W, Lv) float32 unary (small-displacement) terms of each plane.
    cu, cv : (H, W) int32 window centres; label i of u means ``u = cu + i - (Lu - 1) / 2``.
    active : (H, W) bool; inactive pixels and their edges are not part of the graph.

    Returns
    -------
    (label_u, label_v) : (H, W) int32 label indices.
    """
    H, W, Lv, Lu = D.shape
    ru, rv = (Lu - 1) // 2, (Lv - 1) // 2
    Mu = np.zeros((H, W, 4, Lu), dtype=np.float32)  # spatial messages into the u-node
    Mv = np.zeros((H, W, 4, Lv), dtype=np.float32)
    Uu = np.empty((H, W, Lu), dtype=np.float32)  # Ru + message from the v-node
    Uv = np.empty((H, W, Lv), dtype=np.float32)
    s, dd = np.float32(alpha), np.float32(d)
    strips = max(1, min(W, 4 * get_num_threads()))
    # Row blocks of _ROWS_PER_BLOCK rows: enough independent chains to hide a chain's latency, few
    # enough that their messages stay in cache (512 x 512, 5 labels, one thread: 13.4 ms per
    # sweep against 26 ms with 128-row blocks; two threads 6.8 against 11.7 ms).
    blocks = max(1, -(-H // _ROWS_PER_BLOCK))
    _dual_update(D, Ru, Mu, Rv, Uv, active, True)
    _dual_update(D, Rv, Mv, Ru, Uu, active, False)
    for count in range(n_iterations):
        forward = count % 4 < 2
        if count % 2 == 0:
            _pass_h(Mu, Uu, cu, active, ru, s, dd, forward, blocks)
            _pass_v(Mu, Uu, cu, active, ru, s, dd, forward, strips)
            if count % 8 < 4:
                _dual_update(D, Ru, Mu, Rv, Uv, active, True)
        else:
            _pass_h(Mv, Uv, cv, active, rv, s, dd, forward, blocks)
            _pass_v(Mv, Uv, cv, active, rv, s, dd, forward, strips)
            if count % 8 < 4:
                _dual_update(D, Rv, Mv, Ru, Uu, active, False)
    return _decode(D, Ru, Rv, Mu, Mv, active)


def sift_flow_energy(
    D: np.ndarray,
    Ru: np.ndarray,
    Rv: np.ndarray,
    cu: np.ndarray,
    cv: np.ndarray,
    label_u: np.ndarray,
    label_v: np.ndarray,
    active: np.ndarray,
    alpha: float,
    d: float,
) -> float:
    """Energy (Eq. 3) of a labeling on one level, with the arrays of ``_dual_layer_bp``."""
    return float(
        _energy(D, Ru, Rv, cu.astype(np.int32), cv.astype(np.int32), label_u.astype(np.int32),
                label_v.astype(np.int32), active, np.float32(alpha), np.float32(d))
    )


# ---------------------------------------------------------------------------------------------
# pyramid and driver
# ---------------------------------------------------------------------------------------------


def _half_kernel() -> np.ndarray:
    """6 taps: the released code's 5x5 Gaussian (sigma 0.67) convolved with the 2-tap average of
    a 0.5 resize, so output pixel X sits at input 2X + 0.5 (cv2.resize's convention)."""
    g = cv2.getGaussianKernel(5, 0.67).ravel()
    return np.convolve(g, [0.5, 0.5]).astype(np.float32)


@njit(cache=True, fastmath=True, nogil=True)
def _half_row(s, y, k, row):
    """Row ``y`` of ``s (H, W, C) uint8`` smoothed along x by the 6 taps ``k`` and decimated
    (border clamped) into ``row (W2, C) float32``; the taps are summed in their order."""
    W, C = s.shape[1], s.shape[2]
    k0, k1, k2, k3, k4, k5 = k[0], k[1], k[2], k[3], k[4], k[5]
    for X in range(row.shape[0]):
        x0 = min(max(2 * X - 2, 0), W - 1)
        x1 = min(max(2 * X - 1, 0), W - 1)
        x2 = min(2 * X, W - 1)
        x3 = min(2 * X + 1, W - 1)
        x4 = min(2 * X + 2, W - 1)
        x5 = min(2 * X + 3, W - 1)
        for c in range(C):
            v = np.float32(0.0)
            v += k0 * np.float32(s[y, x0, c])
            v += k1 * np.float32(s[y, x1, c])
            v += k2 * np.float32(s[y, x2, c])
            v += k3 * np.float32(s[y, x3, c])
            v += k4 * np.float32(s[y, x4, c])
            v += k5 * np.float32(s[y, x5, c])
            row[X, c] = v


@njit(parallel=True, cache=True, fastmath=True)
def _half_sift(s, k, n_bands=1):
    """Smooth and halve a (H, W, C) uint8 SIFT image (separable 6 taps ``k``, decimated, border
    clamped; float32 sums in tap order, rounded to uint8).

    ``n_bands`` bands of output rows run in parallel (:func:`_downsample_sift`: twice the
    threads); each keeps the x-smoothed input rows it needs in a ring of 8 (consecutive output
    rows share 4 of their 6 input rows), so each input row is smoothed once per band (a band
    smooths again the 4 rows it shares with the one before) and stays in cache instead of a
    full-size float32 intermediate: 2x faster at 300 x 300 x 128. fastmath may fuse a
    multiply-add, so against the two-pass numpy form it is within 1 level on rare entries
    (tests/align/test_sift_flow.py); against the two-pass kernel it replaced (its +0.5 in float64,
    here in float32) the same bytes on the 512-px views measured, not guaranteed: a sum within
    about 3e-8 of a rounding point may round the other way."""
    H, W, C = s.shape
    H2, W2 = (H + 1) // 2, (W + 1) // 2
    k0, k1, k2, k3, k4, k5 = k[0], k[1], k[2], k[3], k[4], k[5]
    out = np.empty((H2, W2, C), dtype=np.uint8)
    n_bands = max(1, min(H2, n_bands))
    for band in prange(n_bands):
        ring = np.empty((8, W2, C), dtype=np.float32)
        held = np.full(8, -8, dtype=np.int64)  # the input row (unclamped) each slot holds
        for Y in range(band * H2 // n_bands, (band + 1) * H2 // n_bands):
            for t in range(6):
                y = 2 * Y + t - 2
                if held[(y + 8) % 8] != y:
                    _half_row(s, min(max(y, 0), H - 1), k, ring[(y + 8) % 8])
                    held[(y + 8) % 8] = y
            # tap t reads input row 2Y + t - 2, held in slot (2Y + t + 6) % 8 (8 slots: a cheap
            # modulo; 6 would do)
            r0, r1, r2 = ring[(2 * Y + 6) % 8], ring[(2 * Y + 7) % 8], ring[(2 * Y) % 8]
            r3, r4, r5 = ring[(2 * Y + 1) % 8], ring[(2 * Y + 2) % 8], ring[(2 * Y + 3) % 8]
            for X in range(W2):
                for c in range(C):
                    v = np.float32(0.0)
                    v += k0 * r0[X, c]
                    v += k1 * r1[X, c]
                    v += k2 * r2[X, c]
                    v += k3 * r3[X, c]
                    v += k4 * r4[X, c]
                    v += k5 * r5[X, c]
                    v = v + np.float32(0.5)
                    out[Y, X, c] = np.uint8(min(max(v, np.float32(0.0)), np.float32(255.0)))
    return out


def _downsample_sift(s: np.ndarray) -> np.ndarray:
    return _half_sift(s, _half_kernel(), 2 * get_num_threads())


def _downsample_mask(m: np.ndarray) -> np.ndarray:
    H, W = m.shape
    p = np.zeros((H + (H & 1), W + (W & 1)), dtype=bool)
    p[:H, :W] = m
    return p.reshape(p.shape[0] // 2, 2, p.shape[1] // 2, 2).any(axis=(1, 3))


def fill_outside(flow: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Copy each inactive pixel's flow from its nearest active pixel (before interpolating it)."""
    if active.all():
        return flow
    idx = ndimage.distance_transform_edt(~active, return_distances=False, return_indices=True)
    return flow[idx[0], idx[1]]


def _upsample_flow(flow: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    H, W = shape
    up = cv2.resize(flow.astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC) * 2.0
    return np.rint(up).astype(np.int32)


def _solve_level(s1, s2, active, cu, cv, r, eta, cfg: SiftFlowConfig, n_iter) -> np.ndarray:
    D = _data_cost(s1, s2, cu, cv, r, r, active)
    if cfg.data_threshold is not None:
        t = np.float32(cfg.data_threshold)
    else:
        # a strided sample of the window costs (no copy of D): the median is a robust statistic
        idx = np.flatnonzero(active.ravel())
        vals = D.reshape(-1, D.shape[2] * D.shape[3])[idx[:: max(1, idx.size // 4000)]].ravel()
        vals = vals[vals >= 0]
        t = np.float32(np.median(vals)) if vals.size else np.float32(1.0)
        t = max(t, np.float32(1e-3))
    _truncate(D, t, active)
    Ru = _range_term(cu, r, eta)
    Rv = _range_term(cv, r, eta)
    lab_u, lab_v = _dual_layer_bp(D, Ru, Rv, cu, cv, active, cfg.alpha, cfg.d, n_iter)
    flow = np.stack([cu + lab_u - r, cv + lab_v - r], axis=-1).astype(np.float32)
    flow[~active] = 0.0
    return flow


@njit(cache=True, nogil=True)
def _gauss_newton_step(terms, fu, fv, iu, iv, lim):
    """One step of the refinement, in place: per pixel the 2 x 2 normal equations of the pooled
    ``terms`` (a, b, c | e, f) with a Levenberg term ``1e-3 (a + c) + 1e-6`` solved by Cramer's
    rule (a singular system: det taken as 1), the flow moved by the solution and kept within
    ``lim`` of the integer flow ``(iu, iv)``. float32, each operation as numpy's elementwise form
    of it did (no fastmath: the same bits)."""
    H, W = fu.shape
    for y in range(H):
        for x in range(W):
            a = terms[y, x, 0]
            b = terms[y, x, 1]
            c = terms[y, x, 2]
            e = terms[y, x, 3]
            f = terms[y, x, 4]
            lam = np.float32(1e-3) * (a + c) + np.float32(1e-6)
            a = a + lam
            c = c + lam
            det = a * c - b * b
            if not det > 0:
                det = np.float32(1.0)
            du = -(c * e - b * f) / det
            dv = -(a * f - b * e) / det
            fu[y, x] = min(max(fu[y, x] + du, iu[y, x] - lim), iu[y, x] + lim)
            fv[y, x] = min(max(fv[y, x] + dv, iv[y, x] - lim), iv[y, x] + lim)


def _pooled(terms: np.ndarray, k: int) -> np.ndarray:
    """The (H, W, 7) Gauss-Newton terms summed over each pixel's k x k window (zeros outside the
    image); one box filter over all channels (the same sums as one filter per channel, tested)."""
    if k <= 1:
        return terms
    return cv2.boxFilter(terms, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)


def _refine_subpixel(s1, s2, flow, active, cfg: SiftFlowConfig) -> np.ndarray:
    fu = flow[:, :, 0].astype(np.float32).copy()
    fv = flow[:, :, 1].astype(np.float32).copy()
    iu, iv = fu.copy(), fv.copy()
    k = 2 * cfg.subpixel_radius + 1
    lim = np.float32(cfg.subpixel_max_shift)
    terms = None
    for _ in range(cfg.subpixel_iterations):
        terms = _pooled(_gauss_newton_terms(s1, s2, fu, fv, active), k)
        _gauss_newton_step(terms, fu, fv, iu, iv, lim)
    out = np.stack([fu, fv], axis=-1).astype(np.float32)
    out[~active] = 0.0
    if cfg.fill_smoothness > 0:
        if terms is None:  # no Gauss-Newton step ran: the model at the integer flow
            terms = _pooled(_gauss_newton_terms(s1, s2, fu, fv, active), k)
        # the pooled model of the last step (at the flow before its update, <= 1 px away)
        P = terms[:, :, [0, 1, 2, 5, 6]]
        A = P[:, :, :3]
        if cfg.fill_residual_scale > 0:
            # robust (Cauchy) weight of the quadratic data model from the normalized residual
            # |s1 - s2(p+f)|^2 / (|s1|^2 + |s2|^2) pooled over the window: 0 for a perfect
            # match, ~1 for unrelated descriptors (noise matched to noise)
            rho = P[:, :, 3] / np.maximum(P[:, :, 4], np.float32(1e-6))
            A = A * (1.0 / (1.0 + (rho / np.float32(cfg.fill_residual_scale)) ** 2))[:, :, None]
        if cfg.fill_confidence_floor > 0:
            # soft-threshold the curvature: below the floor the data term is treated as absent.
            # In 2-D the membrane's energy is scale invariant while a weak data term's anchoring
            # grows with the area of a flat region, so weak curvature must be exactly 0 there.
            tr = A[:, :, 0] + A[:, :, 2]
            shrink = np.maximum(tr - np.float32(cfg.fill_confidence_floor), 0) / np.maximum(tr, np.float32(1e-12))
            A = A * shrink[:, :, None]
        A = np.ascontiguousarray(A, dtype=np.float32)
        A[~active] = 0.0
        out = _smooth_fill(out, A, active, cfg.fill_smoothness, cfg.fill_iterations)
        out[~active] = 0.0
    return out


def _descriptors(image: np.ndarray, cfg: SiftFlowConfig) -> np.ndarray:
    return dense_sift(image, cfg.cell_size, cfg.presmooth_sigma, cfg.sift_truncation,
                      noise_floor=cfg.noise_floor, illumination_sigma=cfg.illumination_sigma,
                      relative_floor=cfg.relative_floor)


def _sum_pool(x: np.ndarray) -> np.ndarray:
    H, W = x.shape[:2]
    p = np.zeros((H + (H & 1), W + (W & 1)) + x.shape[2:], dtype=x.dtype)
    p[:H, :W] = x
    # left + right within each row of a 2 x 2 block, then top + bottom: 5x faster than numpy's sum
    # over the block axes of a reshape. The float32 additions go in another order: positive sums
    # agree within 2 ulp, signed ones (the gradient terms) within about 1.5 eps of the sum of
    # magnitudes (the tests allow rtol 3e-7 and 2 eps of the magnitudes).
    return (p[0::2, 0::2] + p[0::2, 1::2]) + (p[1::2, 0::2] + p[1::2, 1::2])


def _smooth_fill(flow: np.ndarray, A: np.ndarray, active: np.ndarray, lam: float, n_iter: int) -> np.ndarray:
    """Minimize ``sum_p (f_p - f0_p)^T A_p (f_p - f0_p) + lam sum_(p,q) |f_p - f_q|^2``.

    ``f0`` (H, W, 2) is the refined SIFT Flow, ``A`` (H, W, 3) = (a, b, c) the pooled
    Gauss-Newton Hessian of the descriptor data term at ``f0``: the local quadratic model of
    how well the descriptors pin each flow component. Where descriptors carry structure
    (``A`` large) the flow stays; along an edge only the normal component is pinned; in flat
    regions (``A`` ~ 0, e.g. below the noise floor) the flow becomes the membrane
    (harmonic) interpolation of the surrounding reliable flow instead of the piecewise-constant
    fill of truncated L1 smoothness. Solved by cascadic multigrid: red-black Gauss-Seidel from
    the coarsest sum-pooled problem (the Dirichlet energy is scale invariant in 2-D, so ``lam``
    is the same at every level) down to full resolution.
    """
    levels = [(A.astype(np.float32), (A[..., 0] * flow[..., 0] + A[..., 1] * flow[..., 1]).astype(np.float32),
               (A[..., 1] * flow[..., 0] + A[..., 2] * flow[..., 1]).astype(np.float32), active)]
    while min(levels[-1][0].shape[:2]) > 16:
        a, gu, gv, m = levels[-1]
        levels.append((_sum_pool(a), _sum_pool(gu), _sum_pool(gv), _downsample_mask(m)))
    f = None
    lam = np.float32(lam)
    for k in range(len(levels) - 1, -1, -1):
        a, gu, gv, m = levels[k]
        H, W = a.shape[:2]
        if f is None:
            f = np.zeros((H, W, 2), dtype=np.float32)
            a0 = a[..., 0] + a[..., 2]
            f[..., 0] = np.float32(gu.sum() / max(float(a0.sum()), 1e-6)) if a0.sum() > 0 else 0.0
            iters = 4 * max(H, W)
        else:
            f = cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR)
            iters = n_iter
        fu = np.ascontiguousarray(f[..., 0])
        fv = np.ascontiguousarray(f[..., 1])
        aa, bb, cc = (np.ascontiguousarray(a[..., i]) for i in range(3))
        for _ in range(iters):
            _smooth_sweep(fu, fv, aa, bb, cc, gu, gv, m, lam, 0)
            _smooth_sweep(fu, fv, aa, bb, cc, gu, gv, m, lam, 1)
        f = np.stack([fu, fv], axis=-1)
    return f


def _as_image(name: str, a) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        raise InputError(f"sift_flow: {name} is a {type(a).__name__}; expected a numpy (H, W, 3) or (H, W) uint8 array")
    if a.dtype != np.uint8:
        raise InputError(f"sift_flow: {name} has dtype {a.dtype}; expected uint8 (sRGB 0..255)")
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise InputError(f"sift_flow: {name} has shape {a.shape}; expected (H, W, 3) or (H, W)")
    if a.shape[0] < 4 or a.shape[1] < 4:
        raise InputError(f"sift_flow: {name} has shape {a.shape}; expected at least 4x4 pixels")
    return np.ascontiguousarray(a)


def _validate(source, target, mask, config) -> tuple[np.ndarray, np.ndarray, np.ndarray, SiftFlowConfig]:
    source = _as_image("source", source)
    target = _as_image("target", target)
    if source.shape != target.shape:
        raise InputError(
            f"sift_flow: source has shape {source.shape} and target {target.shape}; expected equal shapes"
        )
    H, W = source.shape[:2]
    if mask is None:
        mask = np.ones((H, W), dtype=bool)
    else:
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
            raise InputError(
                f"sift_flow: mask is {type(mask).__name__} of dtype {getattr(mask, 'dtype', None)}; expected a bool array"
            )
        if mask.shape != (H, W):
            raise InputError(f"sift_flow: mask has shape {mask.shape}; expected {(H, W)} (the images' height and width)")
        if not mask.any():
            raise InputError("sift_flow: mask is all False; expected at least one pixel inside the mask")
        mask = np.ascontiguousarray(mask)
    if config is None:
        config = SiftFlowConfig()
    elif not isinstance(config, SiftFlowConfig):
        raise InputError(f"sift_flow: config is a {type(config).__name__}; expected SiftFlowConfig or None")
    return source, target, mask, config


def sift_flow(
    source: np.ndarray,
    target: np.ndarray,
    mask: np.ndarray | None = None,
    config: SiftFlowConfig | None = None,
) -> np.ndarray:
    """Dense SIFT Flow from ``source`` to ``target``.

    Parameters
    ----------
    source, target : (H, W, 3) uint8 sRGB, or (H, W) uint8 grayscale; equal shapes.
    mask : (H, W) bool or None. Only pixels inside count in the energy; the flow outside is 0.
        An all-False mask raises ``InputError``.
    config : SiftFlowConfig or None (defaults of the released code).

    Returns
    -------
    (H, W, 2) float32 flow, ``flow[y, x] = (dx, dy)``: source pixel ``(x, y)`` matches target
    pixel ``(x + dx, y + dy)``. Never NaN. Texture-less (e.g. constant) images give zero
    descriptors, a zero data term, and hence the zero flow preferred by the ``eta`` term.

    Raises
    ------
    InputError
        Wrong type, dtype or shape, different image sizes, a mask of the wrong shape or dtype,
        an all-False mask, or a config that is not a ``SiftFlowConfig``.
    """
    source, target, mask, cfg = _validate(source, target, mask, config)
    s1 = _descriptors(source, cfg)
    s2 = _descriptors(target, cfg)

    pyr = [(s1, s2, mask)]
    while len(pyr) < cfg.n_levels:
        a, b, m = pyr[-1]
        if min(a.shape[0], a.shape[1]) // 2 < cfg.min_top_size:
            break
        pyr.append((_downsample_sift(a), _downsample_sift(b), _downsample_mask(m)))
    n = len(pyr)
    if cfg.iteration_schedule == "original":
        iters = np.rint(np.linspace(cfg.n_iterations, cfg.n_iterations * 0.6, max(n, 1))).astype(int)
    else:  # "coarse_heavy": a level costs 4x less than the one below it, so iterate more there
        iters = [min(cfg.n_top_iterations, cfg.n_iterations * 2**lv) for lv in range(n)]

    flow = None
    finest = min(cfg.bp_finest_level, n - 1)
    for level in range(n - 1, finest - 1, -1):
        a, b, m = pyr[level]
        H, W = a.shape[:2]
        if flow is None:
            cu = np.zeros((H, W), dtype=np.int32)
            cv = np.zeros((H, W), dtype=np.int32)
            r, n_iter = cfg.top_wsize, cfg.n_top_iterations
        else:
            up = _upsample_flow(fill_outside(flow, pyr[level + 1][2]), (H, W))
            cu = np.ascontiguousarray(up[:, :, 0])
            cv = np.ascontiguousarray(up[:, :, 1])
            r, n_iter = cfg.wsize, int(iters[level])
        flow = _solve_level(a, b, m, cu, cv, r, cfg.eta * 2.0**level, cfg, n_iter)
    if finest > 0:  # BP stopped above full resolution: interpolate its flow there (cv2 pixel centres)
        H0, W0 = mask.shape
        coarse = fill_outside(flow, pyr[finest][2]).astype(np.float32)
        flow = cv2.resize(coarse, (W0, H0), interpolation=cv2.INTER_LINEAR) * np.float32(2**finest)

    if cfg.subpixel and cfg.subpixel_iterations > 0:
        flow = _refine_subpixel(s1, s2, flow, mask, cfg)
    flow = np.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
    flow[~mask] = 0.0
    return flow


def warm_up() -> float:
    """Run every numba kernel of SIFT Flow once, on a 48 x 48 pair: loads them from numba's
    on-disk cache (or compiles them), so that a fresh worker's first real pair runs at full speed.
    Returns the seconds it took."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    a = (rng.random((48, 48, 3)) * 255).astype(np.uint8)
    sift_flow(a, np.roll(a, 1, axis=1))
    return time.perf_counter() - t0
