"""The evaluation set's kinds: the default set unchanged, ``all`` cases extending it, the rows
at a given size, the kind and severity read back from a resolved config, the command line."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from consistentex.config import load_config
from consistentex.errors import InputError
from consistentex.evalset import (
    ALL_SEED_OFFSET,
    Shape,
    evalset_rows,
    inconsistency_of,
    parse_kinds,
    write_evalset,
)
from consistentex.manifest import load_manifest

from .conftest import MESHES, REPO

SHAPES = [Shape(f"m{k}.obj", None if k % 3 else f"t{k}.png", "test") for k in range(7)]


def _old_rows(shapes, n, seed=0):
    """The 300-case set's rule before kinds existed, written out again: the reference."""
    kinds = [(k, i) for k in ("content", "illumination", "drift") for i in range(3)]
    keys = {"content": ("perturb.content_severity", (0.3, 0.6, 0.9)),
            "illumination": ("perturb.illumination_severity", (0.1, 0.25, 0.4)),
            "drift": ("perturb.drift_px", (1.0, 3.0, 5.0))}
    rows = []
    for i in range(n):
        r, q = i % len(shapes), i // len(shapes)
        kind, level = kinds[(q + r) % 9]
        key, values = keys[kind]
        flags = [f"{key}={values[level]:g}"] + [f"{keys[k][0]}=0" for k in keys if k != kind]
        rows.append({"id": f"c{i:03d}-{kind}{level + 1}", "mesh": shapes[r].mesh, "synthetic": True,
                     "texture": shapes[r].texture, "seed": seed + i, "flags": flags})
    return rows


def test_default_kinds_give_the_300_case_set_unchanged():
    assert evalset_rows(SHAPES, 300, seed=3) == _old_rows(SHAPES, 300, seed=3)
    assert evalset_rows(SHAPES, 40, kinds="single") == _old_rows(SHAPES, 40)


def test_all_cases_extend_the_single_set_and_go_through_every_shape():
    mixed = evalset_rows(SHAPES, 60, kinds="single,all")
    single = evalset_rows(SHAPES, 60)
    alls = [r for r in mixed if r["id"].endswith("-all")]
    rest = [r for r in mixed if not r["id"].endswith("-all")]
    assert len(mixed) == 60 and len({r["id"] for r in mixed}) == 60
    assert [r["id"] for r in mixed[:4]] == ["c000-content1", "c001-content2", "c002-content3", "a000-all"]
    assert len(alls) == 15 and rest == single[:45]  # the single rows are the default set's first ones
    assert [r["mesh"] for r in alls] == [SHAPES[m % 7].mesh for m in range(15)]
    assert [r["seed"] for r in alls] == [ALL_SEED_OFFSET + m for m in range(15)]
    for r in alls:  # the paper's default severities, all three on
        assert r["flags"] == ["perturb.content_severity=0.9", "perturb.illumination_severity=0.25", "perturb.drift_px=3"]
    assert evalset_rows(SHAPES, 61, kinds="all,single")[:60] == mixed  # a prefix; order of kinds irrelevant
    only = evalset_rows(SHAPES, 5, kinds="all")
    assert [r["id"] for r in only] == [f"a{m:03d}-all" for m in range(5)]
    two = evalset_rows(SHAPES, 6, kinds="drift,all")
    assert [r["id"] for r in two] == ["c000-drift1", "a000-all", "c001-drift2", "a001-all", "c002-drift3", "a002-all"]


def test_size_goes_into_every_rows_flags_before_the_kind():
    rows = evalset_rows(SHAPES, 12, kinds="single,all", size=192)
    assert all(r["flags"][:2] == ["rig.width=192", "rig.height=192"] for r in rows)
    assert [r["flags"][2:] for r in rows] == [r["flags"] for r in evalset_rows(SHAPES, 12, kinds="single,all")]
    with pytest.raises(InputError, match="size"):
        evalset_rows(SHAPES, 3, size=8)


def test_bad_kinds_are_refused_in_one_line():
    with pytest.raises(InputError, match="unknown kind 'colour'"):
        parse_kinds("content,colour")
    with pytest.raises(InputError, match="no kinds"):
        parse_kinds(" , ")
    assert parse_kinds("all drift single") == ("content", "illumination", "drift", "all")


@pytest.mark.parametrize("flags, expected", [
    (["perturb.content_severity=0.6", "perturb.illumination_severity=0", "perturb.drift_px=0"], ("content", "0.6")),
    (["perturb.content_severity=0", "perturb.illumination_severity=0.4", "perturb.drift_px=0"], ("illumination", "0.4")),
    (["perturb.content_severity=0", "perturb.illumination_severity=0", "perturb.drift_px=5"], ("drift", "5")),
    ([], ("all", "0.9/0.25/3")),
    (["perturb.illumination_severity=0"], ("content+drift", "0.9/3")),
    (["perturb.content_fraction=0", "perturb.illumination_severity=0", "perturb.drift_px=0"], ("none", "")),
])
def test_kind_and_severity_from_a_resolved_config(flags, expected):
    cfg = load_config(None, flags).model_dump(mode="json")
    assert inconsistency_of(cfg["perturb"]) == expected


def test_every_row_reads_back_its_kind(tmp_path):
    """Each row of a written set, through the manifest and the config as the sweep resolves it,
    gives back the kind and severity its id names; flat and textured meshes among the 'all' cases."""
    p = write_evalset(tmp_path / "ev", 60, MESHES if MESHES.is_dir() else None, texture_size=32,
                      kinds="single,all", size=192)
    cases = load_manifest(p)
    levels = {"content": ("0.3", "0.6", "0.9"), "illumination": ("0.1", "0.25", "0.4"), "drift": ("1", "3", "5")}
    seen = set()
    for c in cases:
        cfg = load_config(None, list(c.overrides)).model_dump(mode="json")
        assert cfg["rig"]["width"] == cfg["rig"]["height"] == 192
        kind, sev = inconsistency_of(cfg["perturb"])
        name = c.id.split("-", 1)[1]
        if name == "all":
            assert (kind, sev) == ("all", "0.9/0.25/3")
        else:
            assert (kind, sev) == (name[:-1], levels[name[:-1]][int(name[-1]) - 1])
        seen.add(name)
        assert c.mesh.exists() and (c.texture is None or c.texture.exists())
    assert len(seen) == 10
    textures = {str(c.texture).rsplit("_", 1)[-1] for c in cases if c.id.endswith("-all") and c.texture}
    assert {"flat.png", "tiles.png", "detailed.png"} <= textures, textures


def test_command_line(tmp_path):
    env_py = [sys.executable, "-m", "consistentex.evalset"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = lambda *a: subprocess.run([*env_py, *a], capture_output=True, text=True, cwd=REPO, env=env)  # noqa: E731
    r = run(str(tmp_path / "a"), "4", "--texture-size", "32")  # the old positional form
    assert r.returncode == 0, r.stderr
    assert [c.id for c in load_manifest(tmp_path / "a" / "manifest.csv")] == [
        "c000-content1", "c001-content2", "c002-content3", "c003-illumination1"]
    r = run(str(tmp_path / "b"), "--n", "4", "--size", "64", "--kinds", "single,all", "--texture-size", "32")
    assert r.returncode == 0, r.stderr
    cases = load_manifest(tmp_path / "b" / "manifest.csv")
    assert [c.id for c in cases][-1] == "a000-all" and "rig.width=64" in cases[0].overrides
    r = run(str(tmp_path / "c"), "--kinds", "colour")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == ["error: unknown kind 'colour'; expected some of "
                                                                   "content, illumination, drift, all or single"]
    assert "--kinds" in run("-h").stdout
