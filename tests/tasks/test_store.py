import numpy as np
import pytest

from consistentex.errors import StoreError
from consistentex.tasks.store import LOCK_FILE, RunBusyError, RunStore, config_hash, run_lock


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


def test_read_of_an_index_array_equals_zarrs_orthogonal_selection(tmp_path):
    s = RunStore.open(tmp_path / "run.zarr", "meshA", "cfg1")
    a = np.random.default_rng(0).integers(0, 255, (24, 6, 5, 3)).astype(np.uint8)
    s.write_stage("views", {"images": a}, "h1", per_view=("images",))
    arr = s.root["views/images"]
    for idx in ([2, 16, 0, 5, 21, 19, 6, 3, 1, 7, 22, 4], [0, 16], [23], [5, 5, 4], [-1, 0],
                np.array([3, 1, 2]), np.zeros(24, bool) | (np.arange(24) % 5 == 0)):
        got = s.read("views", "images", idx)
        ref = arr.get_orthogonal_selection((np.flatnonzero(idx) if np.asarray(idx).dtype == bool
                                            else np.asarray(idx) % 24,))
        np.testing.assert_array_equal(got, ref)
        np.testing.assert_array_equal(got, a[np.asarray(idx)])
    assert s.read("views", "images", []).shape == (0, 6, 5, 3)
    np.testing.assert_array_equal(s.read("views", "images", np.int64(4)), a[4])
    np.testing.assert_array_equal(s.read("views", "images", (4, slice(1, 3))), a[4, 1:3])  # per-axis
    with pytest.raises(IndexError, match="out of range"):
        s.read("views", "images", [3, 24])


def test_reopen_checks_the_mesh_and_accepts_another_config(tmp_path):
    """The per-stage markers are the only cache key: another config opens the store and its
    stages stay as they are (each one is judged by its own marker); another mesh is refused."""
    s = RunStore.open(tmp_path / "run.zarr", "meshA", "cfg1")
    s.write_stage("views", {"images": np.ones((2, 3), np.uint8)}, "h1")
    RunStore.open(tmp_path / "run.zarr", "meshA", "cfg1")
    with pytest.raises(StoreError, match="another mesh"):
        RunStore.open(tmp_path / "run.zarr", "meshB", "cfg1")
    s2 = RunStore.open(tmp_path / "run.zarr", "meshA", "cfg2")
    assert s2.is_complete("views", "h1") and dict(s2.root.attrs)["config_hash"] == "cfg2"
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


def test_marker_lists_the_arrays_and_is_refused_when_data_is_missing(tmp_path):
    s = RunStore.open(tmp_path / "run.zarr", "m", "c")
    s.write_stage("views", {"images": np.zeros((3, 4, 4, 3), np.uint8), "n": np.int64(5)}, "h", per_view=("images",))
    marker = s.attrs("views")["marker"]
    assert marker["arrays"] == {"images": {"shape": [3, 4, 4, 3], "dtype": "uint8"}, "n": {"shape": [1], "dtype": "int64"}}
    # all-zero chunks are written too, so "every chunk there" is an exact test
    assert sorted(p.name for p in (tmp_path / "run.zarr" / "views" / "images" / "c").iterdir()) == ["0", "1", "2"]
    # marking a stage whose array is not all there is refused, and no marker is written
    s.begin_stage("render")
    arr = s.create_array("render", "depth", (3, 4, 4), np.float32)
    arr[0] = 1.0
    with pytest.raises(StoreError, match=r"render/depth has 1 of 3 chunks"):
        s.mark_complete("render", "h")
    assert "marker" not in s.attrs("render")
    with pytest.raises(StoreError, match=r"render/normal is missing"):
        s.mark_complete("render", "h", arrays={"normal": ((3, 4, 4, 3), np.float32)})
    arr[1:] = 0.0
    s.mark_complete("render", "h")
    assert s.is_complete("render", "h")


@pytest.mark.parametrize("damage", ["chunk", "array", "group"])
def test_a_marker_whose_data_went_missing_is_not_complete(tmp_path, damage):
    """A store inconsistent anyway (marker present, data gone) reports the stage incomplete, so
    the runner redoes it; redoing it makes it complete again."""
    import shutil

    s = RunStore.open(tmp_path / "run.zarr", "m", "c")
    s.write_stage("views", {"images": np.ones((3, 4, 4, 3), np.uint8), "masks": np.ones((3, 4, 4), bool)}, "h",
                  per_view=True)
    assert s.is_complete("views", "h")
    root = tmp_path / "run.zarr" / "views"
    if damage == "chunk":
        (root / "images" / "c" / "1" / "0" / "0" / "0").unlink()
    elif damage == "array":
        shutil.rmtree(root / "masks")
    else:  # the group's arrays gone, its attrs (and marker) left
        shutil.rmtree(root / "images")
        shutil.rmtree(root / "masks")
    s = RunStore.open(tmp_path / "run.zarr", "m", "c")
    assert s.attrs("views")["marker"]["complete"] is True
    assert not s.intact("views") and not s.is_complete("views", "h")
    s.write_stage("views", {"images": np.ones((3, 4, 4, 3), np.uint8), "masks": np.ones((3, 4, 4), bool)}, "h",
                  per_view=True)
    assert s.is_complete("views", "h")


def test_a_marker_without_an_array_list_is_redone(tmp_path):
    s = RunStore.open(tmp_path / "run.zarr", "m", "c")
    s.write_stage("views", {"images": np.ones((2, 3), np.uint8)}, "h")
    s.root["views"].attrs["marker"] = {"complete": True, "config_hash": "h", "inputs": ""}  # an older store
    assert not s.is_complete("views", "h")


_HOLD = """
import sys, time
from consistentex.tasks.store import run_lock
with run_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _holder(folder, seconds):
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(folder), str(seconds)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_run_lock_refuses_a_second_holder_and_names_the_first(tmp_path):
    p = _holder(tmp_path / "run", 30)
    try:
        with pytest.raises(RunBusyError, match=rf"run folder .*run is in use by another consistentex run \(pid {p.pid},"):
            with run_lock(tmp_path / "run"):
                pass
    finally:
        p.kill()
        p.wait()
    with run_lock(tmp_path / "run"):  # released by the OS when the holder dies (SIGKILL)
        assert (tmp_path / "run" / LOCK_FILE).read_text().startswith(f"pid {__import__('os').getpid()},")


def test_run_lock_waits_when_asked(tmp_path):
    import time

    p = _holder(tmp_path / "run", 1.5)
    said = []
    t0 = time.perf_counter()
    with run_lock(tmp_path / "run", wait=True, on_wait=said.append):
        waited = time.perf_counter() - t0
    p.wait()
    assert said and "waiting for it to finish" in said[0] and waited > 0.5


def test_run_lock_refuses_a_file_and_an_unwritable_folder(tmp_path):
    import os

    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(StoreError, match="exists and is not a directory"):
        with run_lock(f):
            pass
    with pytest.raises(StoreError, match="cannot write to run folder .*file/sub: Not a directory"):
        with run_lock(f / "sub"):  # a folder that cannot be made (root can write anywhere else)
            pass
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # (root can write there anyway)
            with pytest.raises(StoreError, match="cannot write to run folder"):
                with run_lock(ro / "sub"):
                    pass
    finally:
        ro.chmod(0o700)


def test_the_finished_run_check_covers_every_file_a_stage_writes(tmp_path):
    """``finished_run`` answers "nothing to do" only when every output file a stage spec names is
    there: its list is the union of the registry's ``outputs``."""
    from types import SimpleNamespace

    from consistentex.tasks.context import FINISHED_OUTPUTS
    from consistentex.tasks.specs import STAGES

    ctx = SimpleNamespace(out_dir=tmp_path)
    named = {str(p.relative_to(tmp_path)) for spec in STAGES if spec.outputs for p in spec.outputs(ctx)}
    assert named == set(FINISHED_OUTPUTS)
