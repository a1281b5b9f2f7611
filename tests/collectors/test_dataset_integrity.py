"""The trajectory dataset survives damage: faults injected into a dataset on disk are named or set aside,
loads never write, the rest of the dataset is untouched, and one writer at a time holds the lock."""

import contextlib
import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from actaim2.collectors import dataset as dataset_module
from actaim2.collectors.dataset import (
    INTEGRITY_KEY,
    DatasetError,
    TrajectoryDataset,
    record_integrity,
    verify_dataset,
)

LOGGER = "actaim2.collectors.dataset"


def _rec(i):
    return TensorDict({
        "action": torch.full((4, 8), float(i)),
        "task_embedding": torch.randn(3, 5),
        "obs_init": {"rgb": torch.full((2, 8, 8, 3), i, dtype=torch.uint8),
                     "depth": torch.full((2, 8, 8, 1), 100 + i, dtype=torch.int16)},
    }, [])


def _info(i):
    return {"object": "door:0", "sampler": "random", "round": 0, "cluster": -1, "score": 0.1 * i,
            "validation": {"delta": [0.0]}}


def _make(root, n=4):
    ds = TrajectoryDataset(root, meta={"camera_size": 8})
    for i in range(n):
        ds.append(_rec(i), _info(i))
    ds.save_state({"threshold": 0.1})
    return ds


def _snapshot(root):
    """{relative path: sha256} of every file of the dataset (the lock file's pid aside)."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def _of(snap, rid):
    return {k: v for k, v in snap.items() if k.startswith(f"records/{rid}/")}


def _others(snap, rids):
    return {k: v for k, v in snap.items() if not any(k.startswith(f"records/{r}/") for r in rids)}


def _legacy(root, rid):
    """Make a record look like one written before integrity entries (its info.json without them)."""
    p = Path(root) / "records" / rid / "info.json"
    info = json.loads(p.read_text())
    del info[INTEGRITY_KEY]
    p.write_text(json.dumps(info))


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


def _open(root, caplog, **kw):
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        return TrajectoryDataset(root, **kw)


def test_append_records_each_files_size_and_checksum(tmp_path):
    ds = _make(tmp_path / "d", n=2)
    folder = tmp_path / "d" / "records" / "0000001"
    info = json.loads((folder / "info.json").read_text())
    files = info[INTEGRITY_KEY]["files"]
    assert info[INTEGRITY_KEY]["algorithm"] == "sha256"
    assert set(files) == {"meta.json", "action.memmap", "task_embedding.memmap", "obs_init/meta.json",
                          "obs_init/rgb.memmap", "obs_init/depth.memmap"}
    for rel, (size, digest) in files.items():  # what `sha256sum` says
        assert size == (folder / rel).stat().st_size and digest == hashlib.sha256((folder / rel).read_bytes()).hexdigest()
    assert record_integrity(folder) == info[INTEGRITY_KEY]
    # the entry is the dataset's: not part of the infos, and an info may not set it
    assert INTEGRITY_KEY not in ds.infos()[1] and INTEGRITY_KEY not in TrajectoryDataset(tmp_path / "d").infos()[1]
    with pytest.raises(ValueError, match="dataset's own"):
        ds.append(_rec(2), {**_info(2), INTEGRITY_KEY: {}})
    before = _snapshot(tmp_path / "d")
    td = ds.load("0000001", checksums=True)
    assert torch.equal(td["obs_init", "depth"], torch.full((2, 8, 8, 1), 101, dtype=torch.int16))
    td["action"][0, 0] = 99.0  # the mapping is copy-on-write: the file keeps its bytes
    assert ds.stack(ds.ids(), select=["action"], checksums=True)["action"][:, 1, 1].tolist() == [0.0, 1.0]
    assert _snapshot(tmp_path / "d") == before


def test_a_changed_byte_is_found_by_the_checksums(tmp_path):
    _make(tmp_path / "d")
    f = tmp_path / "d" / "records" / "0000002" / "obs_init" / "rgb.memmap"
    data = bytearray(f.read_bytes())
    data[5] ^= 0xFF  # bit rot: the size is the same
    f.write_bytes(bytes(data))
    before = _snapshot(tmp_path / "d")
    ds = TrajectoryDataset(tmp_path / "d", create=False)
    assert ds.damaged == {} and ds.load("0000002")["obs_init", "rgb"].shape == (2, 8, 8, 3)  # sizes only
    with pytest.raises(DatasetError, match=r"record 0000002 .*obs_init/rgb\.memmap: sha256 .* when written"):
        ds.load("0000002", checksums=True)
    assert "0000002" in ds.damaged and "0000002" not in ds.ids()
    damaged = TrajectoryDataset(tmp_path / "d", create=False).verify(checksums=True)
    assert list(damaged) == ["0000002"] and "obs_init/rgb.memmap" in damaged["0000002"]
    assert _snapshot(tmp_path / "d") == before


@pytest.mark.parametrize("legacy", [False, True], ids=["recorded", "legacy"])
def test_a_truncated_tensor_file_is_named_and_never_zero_filled(tmp_path, caplog, legacy):
    root = tmp_path / "d"
    _make(root)
    if legacy:  # a record written before sizes were recorded: its memmap meta.json gives them
        for rid in ("0000001", "0000003"):
            _legacy(root, rid)
    clean = _snapshot(root)
    f = root / "records" / "0000003" / "action.memmap"
    os.truncate(f, 10)
    before = _snapshot(root)
    ds = _open(root, caplog, create=False)
    assert _warnings(caplog) == [f"{root}: skipping damaged record 0000003: {ds.damaged['0000003']}"]
    need = "128 when written" if not legacy else "its shape [4, 8] of torch.float32 needs 128"
    assert ds.damaged["0000003"] == f"action.memmap: 10 bytes, {need}"
    assert ds.ids() == ["0000000", "0000001", "0000002"] and len(ds) == 3
    with pytest.raises(DatasetError, match=r"record 0000003 of .* damaged: action\.memmap: 10 bytes"):
        ds.load("0000003")
    assert ds.load("0000001")["action"][0, 0] == 1.0  # the rest is read as before
    assert f.stat().st_size == 10 and _snapshot(root) == before
    assert _others(before, ["0000003"]) == _others(clean, ["0000003"])


def test_a_file_truncated_after_the_scan_is_not_read_as_zeros(tmp_path):
    """The issue's trial: tensordict's default mapping would extend the file, zero-filled."""
    root = tmp_path / "d"
    _make(root)
    ds = TrajectoryDataset(root, create=False)
    f = root / "records" / "0000003" / "action.memmap"
    os.truncate(f, 10)
    before = _snapshot(root)
    with pytest.raises(DatasetError, match=r"record 0000003 .*action\.memmap: 10 bytes"):
        ds.load("0000003")
    with pytest.raises(DatasetError, match="0000003"):  # and it stays damaged
        ds.stack(["0000002", "0000003"])
    assert f.stat().st_size == 10 and _snapshot(root) == before
    assert ds.damaged.keys() == {"0000003"} and ds.ids() == ["0000000", "0000001", "0000002"]


@pytest.mark.parametrize("legacy", [False, True], ids=["recorded", "legacy"])
@pytest.mark.parametrize("file", ["info.json", "meta.json", "obs_init/meta.json"])
def test_garbage_json_in_a_record_names_the_file(tmp_path, caplog, file, legacy):
    root = tmp_path / "d"
    _make(root)
    if legacy:
        _legacy(root, "0000002")
    clean = _snapshot(root)
    (root / "records" / "0000002" / file).write_text("garbage{")
    before = _snapshot(root)
    ds = _open(root, caplog, create=False)
    assert len(_warnings(caplog)) == 1 and "0000002" in _warnings(caplog)[0]
    assert ds.damaged["0000002"].startswith(f"{file}: not valid JSON (Expecting value: line 1 column 1")
    with pytest.raises(DatasetError, match=rf"record 0000002 of .* damaged: {file}: ") as e:
        ds.load("0000002")
    assert not isinstance(e.value.__cause__, json.JSONDecodeError)
    assert len(ds) == 3 and _snapshot(root) == before
    assert _others(before, ["0000002"]) == _others(clean, ["0000002"])


def test_garbage_in_a_recorded_meta_json_of_the_same_size_is_named_by_load(tmp_path):
    root = tmp_path / "d"
    _make(root)
    meta = root / "records" / "0000001" / "meta.json"
    meta.write_text("x" * meta.stat().st_size)  # the recorded size still fits: load parses it
    ds = TrajectoryDataset(root, create=False)
    assert ds.damaged == {}
    with pytest.raises(DatasetError, match=r"record 0000001 .*meta\.json: not valid JSON"):
        ds.load("0000001")


def test_garbage_in_the_datasets_json_files_names_the_file(tmp_path):
    root = tmp_path / "d"
    _make(root)
    (root / "state.json").write_text("{bad")
    before = _snapshot(root)
    ds = TrajectoryDataset(root, create=False)
    with pytest.raises(DatasetError, match=r"state\.json: not valid JSON"):
        _ = ds.state
    with pytest.raises(DatasetError, match=r"state\.json"):
        ds.success_test()
    report = verify_dataset(root)
    assert not report["ok"] and report["damaged"] == {} and "state.json" in report["problems"][0]
    (root / "meta.json").write_text("garbage{")
    before = _snapshot(root)
    with pytest.raises(DatasetError, match=rf"{root}/meta\.json: not valid JSON"):
        TrajectoryDataset(root, create=False)
    with pytest.raises(DatasetError, match=r"meta\.json: not valid JSON"):
        verify_dataset(root)
    with pytest.raises(DatasetError, match=r"meta\.json: not valid JSON"):
        TrajectoryDataset(root)  # a writer refuses too, and leaves the file as it is
    assert _snapshot(root) == before


@pytest.mark.parametrize("legacy", [False, True], ids=["recorded", "legacy"])
def test_a_missing_file_is_named(tmp_path, caplog, legacy):
    root = tmp_path / "d"
    _make(root)
    if legacy:  # (tensordict alone would load the record without the key)
        _legacy(root, "0000001")
    clean = _snapshot(root)
    (root / "records" / "0000001" / "obs_init" / "rgb.memmap").unlink()
    ds = _open(root, caplog, create=False)
    assert ds.damaged == {"0000001": "obs_init/rgb.memmap: missing"} and len(_warnings(caplog)) == 1
    with pytest.raises(DatasetError, match=r"record 0000001 .*obs_init/rgb\.memmap: missing"):
        ds.load("0000001")
    assert _others(_snapshot(root), ["0000001"]) == _others(clean, ["0000001"])


def test_empty_and_half_copied_record_folders_are_set_aside_and_their_ids_never_reused(tmp_path, caplog):
    root = tmp_path / "d"
    ds = _make(root)
    clean = _snapshot(root)
    (root / "records" / "0000004").mkdir()  # an empty record folder
    half = root / "records" / "0000005"  # a copy interrupted before info.json
    half.mkdir()
    for name in ("meta.json", "action.memmap"):
        (half / name).write_bytes((root / "records" / "0000000" / name).read_bytes())
    (root / "records" / "notes.txt").write_text("x")  # not a record at all
    ds = _open(root, caplog)
    assert ds.damaged == {"0000004": "info.json: missing (an empty record folder)",
                          "0000005": "info.json: missing (a record folder left by an interrupted copy)",
                          "notes.txt": "not a record (its name is not a record id)"}
    assert len(_warnings(caplog)) == 3 and len(ds) == 4
    for rid in ("0000004", "0000005"):
        with pytest.raises(DatasetError, match=rf"record {rid} .*info\.json: missing"):
            ds.load(rid)
    assert ds.append(_rec(6), _info(6)) == "0000006"  # one past the damaged ones
    assert _of(_snapshot(root), "0000000") == _of(clean, "0000000")


def test_a_record_left_in_tmp_by_a_killed_writer_is_never_read_and_readers_leave_it(tmp_path, caplog):
    root = tmp_path / "d"
    _make(root)
    half = root / ".tmp" / "0000004-dead"
    half.mkdir(parents=True)
    (half / "action.memmap").write_bytes(b"\0" * 10)
    before = _snapshot(root)
    ds = _open(root, caplog, create=False)  # a reader writes nothing
    assert len(ds) == 4 and ds.damaged == {} and _warnings(caplog) == [] and _snapshot(root) == before
    with TrajectoryDataset(root).writer() as w:  # the next writer removes it
        assert not (root / ".tmp").exists()
        assert w.append(_rec(4), _info(4)) == "0000004"


def test_verify_finds_every_injected_fault_and_quarantine_leaves_a_clean_dataset(tmp_path, caplog):
    root = tmp_path / "d"
    _make(root, n=9)
    _legacy(root, "0000008")
    clean = _snapshot(root)
    rec = root / "records"
    os.truncate(rec / "0000001" / "action.memmap", 10)
    (rec / "0000002" / "info.json").write_text("{bad")
    (rec / "0000003" / "meta.json").write_text("garbage{")
    (rec / "0000004" / "obs_init" / "meta.json").write_text("[]")
    (rec / "0000005" / "task_embedding.memmap").unlink()
    rgb = rec / "0000006" / "obs_init" / "rgb.memmap"
    rgb.write_bytes(bytes([255 - b for b in rgb.read_bytes()]))  # same size: only a checksum sees it
    (rec / "0000009").mkdir()
    os.truncate(rec / "0000008" / "obs_init" / "depth.memmap", 3)
    faults = {"0000001", "0000002", "0000003", "0000004", "0000005", "0000008", "0000009"}
    sound = ["0000000", "0000007"]
    report = verify_dataset(root)
    assert set(report["damaged"]) == faults and not report["ok"] and report["quarantined"] == []
    assert report["records"] == 3
    report = verify_dataset(root, checksums=True)
    assert set(report["damaged"]) == faults | {"0000006"} and report["records"] == 2
    assert "obs_init/depth.memmap: 3 bytes" in report["damaged"]["0000008"]
    report = verify_dataset(root, checksums=True, quarantine=True)
    assert sorted(report["quarantined"]) == sorted(faults | {"0000006"})
    assert sorted(p.name for p in (root / "records").iterdir()) == sound
    assert (root / "quarantine" / "0000002.reason").read_text().startswith("info.json: not valid JSON")
    assert (root / "quarantine" / "0000001" / "action.memmap").stat().st_size == 10  # moved as it was
    ds = _open(root, caplog)
    assert ds.damaged == {} and _warnings(caplog) == [] and ds.ids() == sound
    assert verify_dataset(root, checksums=True)["ok"]
    assert ds.append(_rec(10), _info(10)) == "0000010"  # quarantined ids are not reused either
    after = _snapshot(root)
    for rid in sound:
        assert _of(after, rid) == _of(clean, rid)
    assert after["state.json"] == clean["state.json"] and after["meta.json"] == clean["meta.json"]


def test_one_writer_at_a_time_and_readers_do_not_lock(tmp_path):
    root = tmp_path / "d"
    _make(root)
    w = TrajectoryDataset(root, lock=True)
    assert w.locked
    with pytest.raises(DatasetError, match=rf"another writer \(pid {os.getpid()}\) .*may write to {root}$"):
        TrajectoryDataset(root, lock=True)
    other = TrajectoryDataset(root)
    with pytest.raises(DatasetError, match=f"may write to {root}"):  # a writer without the lock refuses too
        other.append(_rec(9), _info(9))
    with pytest.raises(DatasetError, match=f"may write to {root}"), other.writer():
        pass
    reader = TrajectoryDataset(root, create=False)  # readers open and load while a writer works
    assert reader.load("0000000")["action"][0, 0] == 0.0
    assert w.append(_rec(4), _info(4)) == "0000004"
    w.unlock()
    with other.writer():
        assert other.locked and other.append(_rec(5), _info(5)) == "0000005"
    assert not other.locked
    del other
    w2 = TrajectoryDataset(root, lock=True)  # an object that is collected gives its lock back
    del w2
    assert TrajectoryDataset(root, lock=True).locked


_HOLDER = """
import importlib.util, multiprocessing, sys, time
spec = importlib.util.spec_from_file_location("dataset", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
ds = mod.TrajectoryDataset(sys.argv[2], lock=True)
ds.append(mod.TensorDict({"action": mod.torch.zeros(4, 8)}, []), {"object": "door:0"})
if sys.argv[3] == "fork":  # a collector worker forked while the lock is held
    worker = multiprocessing.get_context("fork").Process(target=time.sleep, args=(120,), daemon=False)
    worker.start()
    print(worker.pid, flush=True)
print("locked", flush=True)
time.sleep(120)
"""


@pytest.mark.parametrize("worker", ["alone", "fork"])
def test_a_lock_left_by_a_killed_writer_does_not_block(tmp_path, worker):
    """Killed with SIGKILL (no clean-up runs), the writer's lock is free again, even while a worker it
    forked lives on."""
    root = tmp_path / "d"
    _make(root)
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, dataset_module.__file__, str(root), worker],
                            stdout=subprocess.PIPE, text=True)
    child = None
    try:
        if worker == "fork":
            child = int(proc.stdout.readline())
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(DatasetError, match=rf"pid {proc.pid}\) .*may write to {root}"):
            TrajectoryDataset(root, lock=True)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert (root / ".lock").read_text().strip() == str(proc.pid)  # the stale file stays: it does not block
        if child is not None:
            os.kill(child, 0)  # the worker is still alive
        ds = TrajectoryDataset(root, lock=True)
        assert ds.locked and ds.ids()[-1] == "0000004" and ds.append(_rec(5), _info(5)) == "0000005"
    finally:
        proc.kill()
        proc.wait()
        if child is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child, signal.SIGKILL)


def test_a_write_that_fails_half_way_leaves_the_dataset_as_it_was(tmp_path, monkeypatch):
    root = tmp_path / "d"
    ds = _make(root, n=3)
    before = _snapshot(root)

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(os, "rename", fail)
        with pytest.raises(OSError, match="No space left"):
            ds.append(_rec(3), _info(3))
    with monkeypatch.context() as m:
        m.setattr(dataset_module, "record_integrity", fail)  # the disk filled while the files were written
        with pytest.raises(OSError, match="No space left"):
            ds.append(_rec(3), _info(3))
    with monkeypatch.context() as m:
        m.setattr(os, "replace", fail)
        with pytest.raises(OSError, match="No space left"):
            ds.save_state({"threshold": 0.9})
    # nothing half-written is visible, nor left behind
    assert _snapshot(root) == before and list((root / ".tmp").iterdir()) == []
    assert ds.ids() == ["0000000", "0000001", "0000002"]
    again = TrajectoryDataset(root, create=False)
    assert again.damaged == {} and len(again) == 3 and again.state == {"threshold": 0.1}
    assert ds.append(_rec(3), _info(3)) == "0000003"  # the next append works
    assert TrajectoryDataset(root, create=False).load("0000003", checksums=True)["action"][0, 0] == 3.0
    after = _snapshot(root)
    assert {k: after[k] for k in before} == before


def test_running_out_of_resources_while_loading_is_not_damage(tmp_path, monkeypatch):
    """A reader out of memory maps or descriptors gets the OSError; the record stays sound."""
    import errno

    ds = _make(tmp_path / "ds", n=2)

    def out_of_maps(*args, **kwargs):
        raise OSError(errno.ENOMEM, "Cannot allocate memory")

    monkeypatch.setattr(TensorDict, "load_memmap", out_of_maps)
    with pytest.raises(OSError, match="Cannot allocate memory"):
        ds.load("0000000")
    assert ds.damaged == {} and "0000000" in ds.ids()
    monkeypatch.undo()
    assert ds.load("0000000")["action"].eq(0).all()


def test_stack_copies_each_record_before_loading_the_next(tmp_path, monkeypatch):
    """At most one record's files are mapped at a time: every earlier record was copied out of its map."""
    ds = _make(tmp_path / "ds", n=4)
    import gc
    import weakref

    loaded, real_load = [], TensorDict.load_memmap

    def tracked(*args, **kwargs):
        td = real_load(*args, **kwargs)
        if "action" in td.keys():  # a record (tensordict also loads its nested tensordicts through here)
            gc.collect()
            assert all(ref() is None for ref in loaded), "an earlier record's memory map is still held"
            loaded.append(weakref.ref(td["action"]))
        return td

    monkeypatch.setattr(TensorDict, "load_memmap", tracked)
    out = ds.stack(ds.ids(), select=["action"])
    assert out.batch_size == torch.Size([4]) and list(out.keys()) == ["action"]
    assert out["action"][:, 0, 0].tolist() == [0.0, 1.0, 2.0, 3.0]


def test_a_file_system_without_flock_is_a_named_error(tmp_path, monkeypatch):
    import errno
    import fcntl

    ds = _make(tmp_path / "ds", n=1)

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with pytest.raises(DatasetError, match=r"cannot lock .*\.lock \(No locks available\)"):
        TrajectoryDataset(tmp_path / "ds").lock()
    assert ds.ids()
