"""Manifest parsing: columns, ids, absolute and manifest-relative paths, flags, methods."""

from pathlib import Path

import pytest

from consistentex.errors import InputError
from consistentex.manifest import (
    PAPER_TABLE,
    VARIANTS,
    case_overrides,
    load_manifest,
    parse_flags,
    parse_methods,
    write_manifest_csv,
)


def _csv(tmp_path: Path, text: str, name: str = "m.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_rows_resolve_against_the_manifest_folder(tmp_path):
    p = _csv(tmp_path, "id,mesh,views,synthetic,texture,seed,method,flags\n"
                       "a,meshes/a.obj,,true,tex/a.png,3,mvs full,--no-select rig.width=64\n"
                       "b,b.glb,views/b/transforms.json,,,,,\n"
                       "# a comment line\n"
                       "c,./sub/../c.obj,,yes,,,,\n")
    a, b, c = load_manifest(p)
    assert a.id == "a" and a.mesh == tmp_path / "meshes" / "a.obj" and a.synthetic
    assert a.texture == tmp_path / "tex" / "a.png" and a.seed == 3
    assert a.methods == ("mvs", "full")
    assert a.overrides == ("select=false", "rig.width=64", "seed=3")
    assert b.views == tmp_path / "views" / "b" / "transforms.json" and not b.synthetic and b.methods is None
    assert c.mesh == tmp_path / "c.obj" and c.row == 3


def test_yaml_list_is_the_same_as_csv(tmp_path):
    y = tmp_path / "m.yaml"
    y.write_text("- {id: a, mesh: meshes/a.obj, synthetic: true, texture: tex/a.png, seed: 3,\n"
                 "   method: [mvs, full], flags: [--no-select, rig.width=64]}\n"
                 "- {id: b, mesh: b.glb, views: views/b/transforms.json}\n")
    c = _csv(tmp_path, "id,mesh,views,synthetic,texture,seed,method,flags\n"
                       "a,meshes/a.obj,,true,tex/a.png,3,mvs;full,--no-select;rig.width=64\n"
                       "b,b.glb,views/b/transforms.json,false,,,,\n")
    assert load_manifest(y) == load_manifest(c)


@pytest.mark.parametrize("path, expect", [
    ("../x.obj", lambda base: base.parent / "x.obj"),
    ("a/b/../../../x", lambda base: base.parent / "x"),
    ("/abs/dir/../x.obj", lambda base: Path("/abs/x.obj")),
    ("~/x.obj", lambda base: Path.home() / "x.obj"),
])
def test_absolute_and_outside_paths_are_taken_as_written(tmp_path, path, expect):
    base = tmp_path / "sweeps"
    base.mkdir()
    (case,) = load_manifest(_csv(base, f"id,mesh,synthetic,texture\na,{path},true,{path}\n"))
    assert case.mesh == expect(base) and case.texture == expect(base)


def test_an_absolute_path_from_a_manifest_elsewhere_runs_the_same_files(tmp_path):
    mesh = tmp_path / "data" / "a.obj"
    views = tmp_path / "data" / "v" / "transforms.json"
    for d in ("data", "elsewhere"):
        (tmp_path / d).mkdir()
    (case,) = load_manifest(_csv(tmp_path / "elsewhere", f"id,mesh,views\na,{mesh},{views}\n"))
    (rel,) = load_manifest(_csv(tmp_path / "data", "id,mesh,views\na,a.obj,v/transforms.json\n"))
    assert case.mesh == rel.mesh == mesh and case.views == rel.views == views


@pytest.mark.parametrize("text, expect", [
    ("id,mesh,synthetic\na,a.obj,true\na,b.obj,true\n", "already used by row 1"),
    ("id,mesh,synthetic\na b,a.obj,true\n", "id 'a b'"),
    ("id,mesh,synthetic\n,a.obj,true\n", "id ''"),
    ("id,mesh,synthetic\n../up,a.obj,true\n", "id '../up'"),
    ("id,mesh,synthetic\na,,true\n", "no mesh"),
    ("id,mesh,synthetic\na,a.obj,\n", "give views"),
    ("id,mesh,synthetic,views\na,a.obj,true,v.json\n", "not both"),
    ("id,mesh,views,texture\na,a.obj,v.json,t.png\n", "texture goes with synthetic"),
    ("id,mesh,synthetic\na,a.obj,maybe\n", "synthetic must be true or false"),
    ("id,mesh,synthetic,seed\na,a.obj,true,-1\n", "seed must be a non-negative integer"),
    ("id,mesh,synthetic,method\na,a.obj,true,fancy\n", "unknown method 'fancy'"),
    ("id,mesh,synthetic,flags\na,a.obj,true,--fast\n", "unknown switch '--fast'"),
    ("id,mesh,synthetic,flags\na,a.obj,true,rig.width\n", "must look like key.sub=value"),
    ("id,mesh,synthetic,colour\na,a.obj,true,red\n", "unknown column 'colour'"),
    ("id,mesh,synthetic\na,a.obj,true,extra\n", "more cells"),
    ("id,mesh,synthetic\n", "no cases"),
])
def test_malformed_rows_are_refused_in_one_line(tmp_path, text, expect):
    with pytest.raises(InputError) as e:
        load_manifest(_csv(tmp_path, text))
    assert expect in str(e.value) and "\n" not in str(e.value)


def test_files_and_formats(tmp_path):
    with pytest.raises(InputError, match="manifest not found"):
        load_manifest(tmp_path / "nope.csv")
    with pytest.raises(InputError, match="not a file"):
        load_manifest(tmp_path)
    with pytest.raises(InputError, match="unknown format"):
        load_manifest(_csv(tmp_path, "x", "m.txt"))
    with pytest.raises(InputError, match="list of mappings"):
        load_manifest(_csv(tmp_path, "a: 1\n", "m.yaml"))
    with pytest.raises(InputError, match="not valid YAML"):
        load_manifest(_csv(tmp_path, "- [a\n", "m.yml"))


def test_methods_and_flags():
    assert parse_methods("all") == PAPER_TABLE == tuple(VARIANTS)[:8]  # full-residual is not in the table
    assert parse_methods("mvs, full mvs") == ("mvs", "full")
    assert parse_methods(["average", "all"])[0] == "average" and len(parse_methods(["average", "all"])) == 8
    with pytest.raises(InputError, match="unknown method"):
        parse_methods("full-no-everything")
    assert parse_flags("--iterations=2 --up=z --no-align --allow-missing-texture a.b=1") == (
        "alternation.iterations=2", "rig.up=+z", "alternation.align=false", "allow_missing_texture=true", "a.b=1")
    for bad in ("--iterations=0", "--up=w", "=3"):
        with pytest.raises(InputError):
            parse_flags(bad)


def test_variant_overrides_then_case_flags(tmp_path):
    (case,) = load_manifest(_csv(tmp_path, "id,mesh,synthetic,flags,seed\na,a.obj,true,alternation.iterations=2,5\n"))
    assert case_overrides(case, "full-1-iter") == ("full", ["alternation.iterations=1", "alternation.iterations=2", "seed=5"])
    assert case_overrides(case, "mvs") == ("mvs", ["alternation.iterations=2", "seed=5"])
    # every variant's overrides are valid config keys of the method it names
    from consistentex.config import load_config

    for name, (method, extra) in VARIANTS.items():
        load_config(None, list(extra), method=method)


def test_write_then_load_round_trip(tmp_path):
    rows = [{"id": "a", "mesh": "m/a.obj", "synthetic": True, "texture": "t/a.png", "seed": 2,
             "flags": ["perturb.drift_px=1", "--no-select"]},
            {"id": "b", "mesh": "m/b.obj", "views": "v/transforms.json"}]
    p = write_manifest_csv(tmp_path / "eval.csv", rows)
    a, b = load_manifest(p)
    assert a.overrides == ("perturb.drift_px=1", "select=false", "seed=2") and a.texture == tmp_path / "t" / "a.png"
    assert b.views == tmp_path / "v" / "transforms.json"
