import numpy as np
import pytest

from consistentex.errors import StoreError
from consistentex.tasks.store import RunStore, config_hash


def test_stage_round_trip_and_marker(tmp_path):
    s = RunStore.open(tmp_path / "run.zarr", "meshA", "cfg1")
    a = np.arange(2 * 4 * 5 * 3, dtype=np.uint8).reshape(2, 4, 5, 3)
    assert not s.is_complete("views", "h1")
    s.write_stage("views", {"images": a, "labels": np.arange(7)}, "h1", inputs="render:x", per_view=("images",))
    assert s.is_complete("views", "h1", "render:x")
    assert not s.is_complete("views", "h2", "render:x")  # another stage config
    assert not s.is_complete("views", "h1", "render:y")  # other inputs
    np.testing.assert_array_equal(s.read("views", "images"), a)
    np.testing.assert_array_equal(s.read("views", "images", 1), a[1])
    assert s.root["views/images"].chunks == (1, 4, 5, 3)  # one chunk per view
    assert s.root["views/labels"].chunks == (7,)  # per-face arrays: one chunk


def test_reopen_checks_mesh_and_config(tmp_path):
    RunStore.open(tmp_path / "run.zarr", "meshA", "cfg1")
    RunStore.open(tmp_path / "run.zarr", "meshA", "cfg1")
    with pytest.raises(StoreError, match="another mesh"):
        RunStore.open(tmp_path / "run.zarr", "meshB", "cfg1")
    with pytest.raises(StoreError, match="another config"):
        RunStore.open(tmp_path / "run.zarr", "meshA", "cfg2")
    (tmp_path / "junk").mkdir()
    with pytest.raises(StoreError):
        RunStore.open(tmp_path / "junk", "meshA", "cfg1")


def test_half_written_stage_is_redone(tmp_path):
    s = RunStore.open(tmp_path / "run.zarr", "m", "c")
    # A stage killed half-way: arrays written, no marker.
    s.begin_stage("render")
    s.write_array("render", "depth", np.ones((3, 4, 4), np.float32))
    assert not s.is_complete("render", "h")
    s2 = RunStore.open(tmp_path / "run.zarr", "m", "c")
    assert not s2.is_complete("render", "h")
    g = s2.begin_stage("render")  # redo clears what was there
    assert "depth" not in g
    s2.write_stage("render", {"depth": np.zeros((3, 4, 4), np.float32)}, "h")
    assert s2.is_complete("render", "h")


def test_config_hash_stable():
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
