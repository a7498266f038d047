"""Stage II in the flow: on spot with synthetic candidates (6 of 26 with changed content), the
selection leaves most corrupted views out; `best-view` textured from the selection beats
`best-view` from all candidates (measured at 256 px: 18.58 dB against 16.54 dB), and `mvs`, whose
outlier removal already discounts changed content, stays close (all 19.80 dB, all clean views
19.81 dB, selection 19.68 dB)."""

import json
from pathlib import Path

import pytest

from consistentex.flows.texture import texture_mesh

from ..conftest import mesh_path

pytestmark = [pytest.mark.slow, pytest.mark.gl]

# 256 px: at 160 px the same seed left out only 2 of the 6 corrupted views (fewer, blurrier
# samples per vertex); see the report of the change.
# selection.redundancy = 1: the paper's single cover, whose job is to leave views out (the default
# triple cover keeps all 26 candidates of spot; benchmarks/results/ablation_redundant.json).
def _run(out: Path, select: bool, method: str = "mvs") -> dict:
    cfg = {"select": select, "seed": 0, "method": method, "rig": {"width": 256, "height": 256},
           "bake": {"size": 512}, "eval": {"held_out_views": 4}, "selection": {"redundancy": 1}}
    return texture_mesh(str(mesh_path("spot", "spot_triangulated.obj")), str(out),
                        texture=str(mesh_path("spot", "spot_texture.png")), config=cfg)


def test_selection_improves_best_view(tmp_path):
    base = _run(tmp_path / "all", select=False, method="best-view")
    sel = _run(tmp_path / "sel", select=True, method="best-view")
    assert sel["psnr"] > base["psnr"] + 0.5, (sel["psnr"], base["psnr"])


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
