"""Stage II as the pipeline runs it (select_candidates): candidates of another texture leave the
candidate set before scoring, and the rest is the same selection as without them."""

from __future__ import annotations

import numpy as np
import pytest

from consistentex.select.scores import SelectConfig
from consistentex.select.stage import select_candidates


@pytest.mark.gl
def test_views_of_another_texture_are_left_out_and_the_rest_selected_as_without_them(spot_render):
    mesh, cams, gb = spot_render
    clean = gb.albedo
    wrong = [3, 11, 17]
    views = clean.copy()
    for k in wrong:  # another texture: hue-like channel rotation and rows flipped, inside the silhouette
        other = np.ascontiguousarray(clean[k][::-1, :, ::-1])
        views[k] = np.where(gb.mask[k][..., None], other, clean[k])
    cfg = SelectConfig()
    res = select_candidates(mesh, gb, cams, views, cfg)
    assert np.flatnonzero(res.outliers).tolist() == wrong
    assert not set(res.selection.indices) & set(wrong)
    assert res.selection.n_views == len(cams) and res.selection.z_rounds.shape[1] == len(cams)
    assert (res.scores[wrong] == 1.0).all() and not res.coverage[:, wrong].any()
    # the same selection as Stage II run on the other candidates alone
    keep = [k for k in range(len(cams)) if k not in wrong]
    from consistentex.render import subset_gbuffers
    alone = select_candidates(mesh, subset_gbuffers(gb, keep), [cams[k] for k in keep], views[keep], cfg)
    assert not alone.outliers.any()
    assert [keep[i] for i in alone.selection.indices] == list(res.selection.indices)
    np.testing.assert_allclose(res.scores[keep], alone.scores)
    # off: every candidate is scored, and the wrong ones are the worst
    off = select_candidates(mesh, gb, cams, views, cfg.model_copy(update={"outlier_z": None}))
    assert not off.outliers.any()
    assert set(np.argsort(off.scores)[-3:].tolist()) == set(wrong)
    # clean views: nothing is left out
    assert not select_candidates(mesh, gb, cams, clean, cfg).outliers.any()
