"""Export: GLB and OBJ+MTL+PNG load back (trimesh, consistentex's loader), keep the input
coordinates, pass the Khronos glTF validator, and are written atomically."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

import consistentex.export as export_mod
from consistentex.errors import InputError
from consistentex.export import export_glb, export_obj, vertex_normals
from consistentex.mesh import load_mesh

REPO = Path(__file__).resolve().parents[1]
VALIDATOR_JS = REPO / "scripts" / "validate_gltf.js"


@pytest.fixture(scope="module")
def textured(spot):
    """spot's geometry with UVs in [0, 1] and a random texture (exact round trips are checkable)."""
    uv = np.clip(spot.uv, 0.0, 1.0)
    tex = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)  # not square on purpose
    return spot.vertices, spot.faces, uv, tex


def _glb_json(path: Path) -> dict:
    data = path.read_bytes()
    magic, version, _ = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2
    n, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A
    return json.loads(data[20 : 20 + n])


def _loaded_geometry(path: Path) -> trimesh.Trimesh:
    scene = trimesh.load(str(path), force="scene", process=False)
    geoms = list(scene.geometry.values())
    assert len(geoms) == 1
    return geoms[0]


def test_glb_round_trip_trimesh(tmp_path, textured):
    V, F, uv, tex = textured
    out = export_glb(tmp_path / "spot.glb", V, F, uv, tex)
    g = _loaded_geometry(out)
    assert g.vertices.shape == V.shape
    assert np.abs(g.vertices - V).max() < 1e-6  # float32 positions, input coordinates
    assert np.array_equal(g.faces, F)
    assert np.abs(g.visual.uv - uv).max() < 1e-6  # trimesh undoes glTF's v flip
    img = np.asarray(g.visual.material.baseColorTexture.convert("RGB"))
    assert np.array_equal(img, tex)
    n = np.asarray(g.vertex_normals)
    assert np.allclose(n, vertex_normals(V, F), atol=1e-5)


def test_glb_material_and_uv_convention(tmp_path, textured):
    V, F, uv, tex = textured
    out = export_glb(tmp_path / "u.glb", V, F, uv, tex, unlit=True)
    js = _glb_json(out)
    mat = js["materials"][0]
    assert mat["pbrMetallicRoughness"]["metallicFactor"] == 0
    assert mat["pbrMetallicRoughness"]["roughnessFactor"] == 1
    assert "KHR_materials_unlit" in mat["extensions"] and js["extensionsUsed"] == ["KHR_materials_unlit"]
    assert js["images"][0]["mimeType"] == "image/png"
    assert set(js["meshes"][0]["primitives"][0]["attributes"]) == {"POSITION", "NORMAL", "TEXCOORD_0"}
    # the raw TEXCOORD_0 data is 1 - v (glTF origin top-left)
    data = out.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    bin_start = 20 + n + 8
    acc = js["accessors"][js["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
    bv = js["bufferViews"][acc["bufferView"]]
    raw = np.frombuffer(data, np.float32, acc["count"] * 2, bin_start + bv["byteOffset"]).reshape(-1, 2)
    assert np.allclose(raw[:, 1], 1 - uv[:, 1], atol=1e-6)
    assert "extensions" not in _glb_json(export_glb(tmp_path / "p.glb", V, F, uv, tex)).get("materials", [{}])[0]


def test_glb_round_trip_through_load_mesh(tmp_path, duck):
    # Duck's coordinates are large (~100) and come from float32: they survive exactly
    uv = np.clip(duck.uv, 0, 1)
    out = export_glb(tmp_path / "duck.glb", duck.vertices, duck.faces, uv, duck.textures[0])
    m = load_mesh(out)
    assert np.abs(m.vertices - duck.vertices).max() < 1e-6
    assert np.array_equal(m.faces, duck.faces)
    assert np.array_equal(m.textures[0], duck.textures[0])
    assert np.allclose(m.to_unit, duck.to_unit)


def test_obj_round_trip(tmp_path, textured):
    V, F, uv, tex = textured
    out = export_obj(tmp_path / "spot.obj", V, F, uv, tex)
    assert (tmp_path / "spot.mtl").is_file() and (tmp_path / "spot.png").is_file()
    g = trimesh.load(str(out), process=False)
    assert g.vertices.shape == V.shape
    assert np.abs(g.vertices - V).max() < 1e-12  # 17 significant digits: exact
    assert np.array_equal(g.faces, F)
    assert np.abs(g.visual.uv - uv).max() < 1e-12
    assert np.array_equal(np.asarray(g.visual.material.image.convert("RGB")), tex)
    m = load_mesh(out)
    assert np.array_equal(m.textures[0], tex)
    assert np.abs(m.vertices - V).max() < 1e-12


def test_writes_are_atomic(tmp_path, textured, monkeypatch):
    V, F, uv, tex = textured
    target = tmp_path / "m.glb"
    target.write_bytes(b"previous")

    def boom(fd):
        raise OSError("disk full")

    monkeypatch.setattr(export_mod.os, "fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        export_glb(target, V, F, uv, tex)
    with pytest.raises(OSError, match="disk full"):
        export_obj(tmp_path / "m.obj", V, F, uv, tex)
    assert target.read_bytes() == b"previous"  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.glb"]  # no temp or partial files


def test_export_rejects_bad_inputs(tmp_path, textured):
    V, F, uv, tex = textured
    with pytest.raises(InputError, match="uv"):
        export_glb(tmp_path / "a.glb", V, F, uv[:-1], tex)
    with pytest.raises(InputError, match="texture"):
        export_glb(tmp_path / "a.glb", V, F, uv, tex.astype(np.float32))
    with pytest.raises(InputError, match="face indices"):
        export_obj(tmp_path / "a.obj", V, F + len(V), uv, tex)
    with pytest.raises(InputError, match="vertices"):
        export_glb(tmp_path / "a.glb", V[:, :2], F, uv, tex)
    with pytest.raises(InputError, match="directory"):
        export_glb(tmp_path / "missing" / "a.glb", V, F, uv, tex)
    with pytest.raises(InputError, match="texture_name"):
        export_obj(tmp_path / "a.obj", V, F, uv, tex, texture_name="t.jpg")


def _validator_or_skip():
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the Khronos glTF validator runs on Node.js")
    if not (REPO / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("node_modules/gltf-validator is missing: run `npm ci` at the repository root")
    return node


@pytest.mark.parametrize("unlit", [False, True])
def test_glb_passes_khronos_validator(tmp_path, textured, unlit):
    node = _validator_or_skip()
    V, F, uv, tex = textured
    out = export_glb(tmp_path / "v.glb", V, F, uv, tex, unlit=unlit)
    proc = subprocess.run([node, str(VALIDATOR_JS), str(out)], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert report["numErrors"] == 0, report["errors"]
    assert report["numWarnings"] == 0, report["warnings"]


def test_validator_script_reports_errors(tmp_path):
    node = _validator_or_skip()
    bad = tmp_path / "bad.gltf"
    bad.write_text(json.dumps({"asset": {"version": "2.0"}, "meshes": [{"primitives": []}]}))
    proc = subprocess.run([node, str(VALIDATOR_JS), str(bad)], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert json.loads(proc.stdout)["numErrors"] > 0
