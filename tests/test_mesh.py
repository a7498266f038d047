import numpy as np
import pytest

from consistentex.errors import MeshError
from consistentex.mesh import load_mesh, validate_mesh

from .conftest import mesh_path


@pytest.mark.parametrize("rel, faces, textured", [
    (("spot", "spot_triangulated.obj"), 5856, False),  # names no MTL: untextured unless given
    (("mug", "mug.obj"), 24544, True),
    (("duck", "Duck.glb"), 4212, True),
    (("fuze", "fuze.obj"), 1000, True),
    (("bunny", "bunny.ply"), 16301, False),
    (("bell_pepper", "yellow_bell_pepper_no_stem_low.gltf"), 968, True),
])
def test_load_real_meshes(rel, faces, textured):
    m = load_mesh(mesh_path(*rel))
    assert m.n_faces <= faces and m.n_faces > 0.99 * faces
    assert m.has_texture == textured
    U = m.unit_vertices
    c = 0.5 * (U.min(0) + U.max(0))
    np.testing.assert_allclose(c, 0, atol=1e-9)
    assert abs(np.linalg.norm(U, axis=1).max() - 1.0) < 1e-9
    np.testing.assert_allclose(m.from_unit(U), m.vertices, atol=1e-9)


def test_scene_of_parts_keeps_each_texture():
    m = load_mesh(mesh_path("milk_truck", "CesiumMilkTruck.glb"))
    assert m.has_texture
    assert len(m.textures) >= 4 and m.face_material.max() == len(m.textures) - 1
    big = [t for t in m.textures if t.shape[0] > 1]
    small = [t for t in m.textures if t.shape[0] == 1]  # untextured parts keep their base colour
    assert big and small


def test_texture_argument_applies_image():
    m = load_mesh(mesh_path("spot", "spot_triangulated.obj"), texture=mesh_path("spot", "spot_texture.png"))
    assert m.has_texture and m.textures[0].shape == (1024, 1024, 3)


def test_refusals(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "nope.obj")
    (tmp_path / "a.xyz").write_text("1 2 3")
    with pytest.raises(MeshError, match="unsupported mesh format '.xyz'"):
        load_mesh(tmp_path / "a.xyz")
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(tmp_path / "empty.obj")
    (tmp_path / "bad.glb").write_bytes(b"not a glb at all")
    with pytest.raises(MeshError, match="cannot read"):
        load_mesh(tmp_path / "bad.glb")
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    with pytest.raises(MeshError, match="not finite"):
        validate_mesh(np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), [[0, 1, 2]])
    with pytest.raises(MeshError, match="out of range"):
        validate_mesh(V, [[0, 1, 3]])
    with pytest.raises(MeshError, match="all 1 faces are degenerate"):
        validate_mesh(V, [[0, 1, 1]])
    with pytest.raises(MeshError, match="exceeds the limit of 1"):
        validate_mesh(np.vstack([V, V + 1]), [[0, 1, 2], [3, 4, 5]], max_faces=1)
    with pytest.raises(MeshError, match="out of range"):
        (tmp_path / "oob.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
        load_mesh(tmp_path / "oob.obj")


def test_degenerate_faces_dropped_with_warning():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0], [2, 0, 0]])
    with pytest.warns(UserWarning, match="dropped 1 degenerate"):
        m = validate_mesh(V, [[0, 1, 2], [0, 1, 3]])
    assert m.n_faces == 1


def test_fingerprint_changes_with_geometry(spot):
    from dataclasses import replace

    m2 = replace(spot, vertices=spot.vertices + 1e-3)
    assert spot.fingerprint() != m2.fingerprint()
    assert spot.fingerprint() == replace(spot).fingerprint()


def test_missing_obj_textures_are_found_and_refused_unless_warned(tmp_path):
    from consistentex.mesh import missing_obj_textures

    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\n"
    (tmp_path / "a.obj").write_text("mtllib a.mtl\n" + tri)
    (tmp_path / "a.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd -s 1 1 1 -bm 0.5 tex dir/my tex.png\n")
    assert missing_obj_textures(tmp_path / "a.obj") == ["texture 'tex dir/my tex.png' named in a.mtl is missing"]
    with pytest.raises(MeshError, match="texture 'tex dir/my tex.png' named in a.mtl is missing"):
        load_mesh(tmp_path / "a.obj")
    m = load_mesh(tmp_path / "a.obj", missing_texture="warn")
    assert m.missing_textures == ("texture 'tex dir/my tex.png' named in a.mtl is missing",)
    (tmp_path / "tex dir").mkdir()
    from PIL import Image

    Image.fromarray(np.full((4, 4, 3), 90, np.uint8)).save(tmp_path / "tex dir" / "my tex.png")
    assert missing_obj_textures(tmp_path / "a.obj") == []
    # on disk, but trimesh's OBJ reader drops images with map_Kd options: refused the same way
    with pytest.raises(MeshError, match=r"texture 'tex dir/my tex.png' named in a.mtl could not be loaded \(map_Kd options"):
        load_mesh(tmp_path / "a.obj")
    (tmp_path / "a.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex dir/my tex.png\n")
    m = load_mesh(tmp_path / "a.obj")
    assert m.has_texture and m.textures[0].shape == (4, 4, 3) and not m.missing_textures
    (tmp_path / "b.obj").write_text("mtllib gone.mtl\n" + tri)
    assert missing_obj_textures(tmp_path / "b.obj") == ["its material file 'gone.mtl' is missing"]


def test_directory_and_empty_files_say_so(tmp_path):
    (tmp_path / "d.obj").mkdir()
    with pytest.raises(MeshError, match="is a directory; expected a mesh file"):
        load_mesh(tmp_path / "d.obj")
    (tmp_path / "e.glb").write_bytes(b"")
    with pytest.raises(MeshError, match=r"is empty \(0 bytes\)"):
        load_mesh(tmp_path / "e.glb")
