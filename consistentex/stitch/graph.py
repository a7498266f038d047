"""Face adjacency of a triangle mesh: the neighbourhood of the per-face label MRFs.

Two faces are adjacent when they share an edge (both of its vertices). Found without Python
loops over faces: every face contributes its three edges as sorted vertex pairs, the pairs are
sorted by a single integer key, and runs of equal keys are the faces around one edge.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def _check_faces(faces: np.ndarray) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and (not np.issubdtype(f.dtype, np.integer) or f.min() < 0):
        raise InputError(f"faces must hold non-negative integer vertex indices, got dtype {f.dtype}")
    return f.astype(np.int64, copy=False)


def face_adjacency(faces: np.ndarray, return_edges: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Pairs of faces that share an edge.

    Parameters
    ----------
    faces : (F, 3) int
        Vertex indices of each triangle.
    return_edges : bool
        Also return the shared edge of each pair.

    Returns
    -------
    pairs : (E, 2) int64
        Face indices ``(a, b)`` with ``a < b``, each pair once, sorted lexicographically. Around a
        non-manifold edge (k > 2 faces) every pair of its faces is listed. Faces with a repeated
        vertex (degenerate) contribute only their distinct edges.
    edges : (E, 2) int64, only when ``return_edges``
        The shared edge's vertex indices ``(u, v)`` with ``u < v``, row for row with ``pairs``
        (when two faces share more than one edge, the pair is listed once with one of them).
    """
    f = _check_faces(faces)
    F = len(f)
    empty = np.zeros((0, 2), dtype=np.int64)
    if F == 0:
        return (empty, empty.copy()) if return_edges else empty
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2), row 3i+k from face i
    owner = np.repeat(np.arange(F, dtype=np.int64), 3)
    keep = e[:, 0] != e[:, 1]  # a degenerate face's collapsed edge is no edge
    e, owner = e[keep], owner[keep]
    nv = int(f.max()) + 1
    key = e[:, 0] * nv + e[:, 1]
    order = np.lexsort((owner, key))
    key, owner, e = key[order], owner[order], e[order]
    # Drop a face listed twice on one edge (a face with two identical edges is degenerate).
    dup = np.zeros(len(key), dtype=bool)
    dup[1:] = (key[1:] == key[:-1]) & (owner[1:] == owner[:-1])
    key, owner, e = key[~dup], owner[~dup], e[~dup]

    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    # The manifold case, two faces on an edge, vectorized.
    s2 = starts[counts == 2]
    pa, pb, pe = [owner[s2]], [owner[s2 + 1]], [e[s2]]
    # Non-manifold edges: every pair of the faces around them (rare, so a loop is fine).
    for s, c in zip(starts[counts > 2], counts[counts > 2]):
        ia, ib = np.triu_indices(int(c), k=1)
        pa.append(owner[s + ia])
        pb.append(owner[s + ib])
        pe.append(np.repeat(e[s][None], len(ia), axis=0))
    a = np.concatenate(pa)
    b = np.concatenate(pb)
    ed = np.concatenate(pe)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    pairs = np.stack([lo, hi], axis=1)
    if len(pairs) == 0:
        return (empty, empty.copy()) if return_edges else empty
    pairs, idx = np.unique(pairs, axis=0, return_index=True)
    if return_edges:
        return pairs.astype(np.int64), ed[idx].astype(np.int64)
    return pairs.astype(np.int64)


def seam_edges(pairs: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(E,) bool: adjacent face pairs whose two faces carry different labels, both ``>= 0``."""
    la = labels[pairs[:, 0]]
    lb = labels[pairs[:, 1]]
    return (la != lb) & (la >= 0) & (lb >= 0)
