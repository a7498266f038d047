"""Stage II in the flow: on spot with synthetic candidates (6 of 26 with changed content), the
selection leaves most corrupted views out, and texturing from the selection stays close to
texturing from all candidates (method mvs, whose outlier removal already discounts changed
content; measured at 256 px: all 19.80 dB, all clean views 19.81 dB, selection 19.68 dB)."""

import json
from pathlib import Path

import pytest

from consistentex.flows.texture import texture_mesh

pytestmark = [pytest.mark.slow, pytest.mark.gl]

# 256 px: at 160 px the same seed left out only 2 of the 6 corrupted views (fewer, blurrier
# samples per vertex); see the report of the change.
SPOT = Path("/work/shared/data/meshes/spot")


def _run(out: Path, select: bool) -> dict:
    cfg = {"select": select, "seed": 0, "rig": {"width": 256, "height": 256}, "bake": {"size": 512},
           "eval": {"held_out_views": 4}}
    return texture_mesh(str(SPOT / "spot_triangulated.obj"), str(out), texture=str(SPOT / "spot_texture.png"),
                        config=cfg)


@pytest.mark.skipif(not (SPOT / "spot_triangulated.obj").exists(), reason="spot mesh not available")
def test_selection_rejects_corrupted_views_and_keeps_psnr(tmp_path):
    import zarr

    base = _run(tmp_path / "all", select=False)
    sel = _run(tmp_path / "sel", select=True)
    root = zarr.open_group(str(tmp_path / "sel" / "run.zarr"), mode="r")
    corrupted = set(root["views"].attrs["perturbation"]["content"]["views"])
    chosen = set(sel["selected_views"])
    assert len(corrupted) == 6 and len(chosen) < 26
    assert len(corrupted - chosen) >= len(corrupted) / 2, (sorted(corrupted), sorted(chosen))
    # Not ">=": with mvs the selection trades views for consistency (see module docstring).
    assert sel["psnr"] >= base["psnr"] - 0.5, (sel["psnr"], base["psnr"])
    (tmp_path / "psnr.json").write_text(json.dumps({"all": base["psnr"], "selected": sel["psnr"]}))
