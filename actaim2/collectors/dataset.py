"""ActAIM2's trajectory dataset on disk: atomic, append-only, resumable, checked. A dataset folder::

    DIR/meta.json          how the data was collected (objects, cameras, encoder, ...)
    DIR/state.json         the collection loop's state (success threshold, rounds)
    DIR/records/0000000/   one trajectory: a tensordict memmap and info.json, its metadata (object, sampler,
                           round, cluster, score, validation; "integrity": its files' sizes and SHA-256)
    DIR/.tmp/              records being written (never read; removed by the next writer)
    DIR/.lock              the writer's lock (an fcntl.flock, see TrajectoryDataset.lock)
    DIR/quarantine/        damaged records set aside (see verify_dataset)

Records are written into ``.tmp`` and renamed into ``records/``, JSON files replaced by a rename: a killed
collection loses at most one trajectory, and resuming never duplicates one. A damaged record is logged once,
listed in :attr:`TrajectoryDataset.damaged` and left out; loading it raises :class:`DatasetError` naming the
record, the file and the problem. Loads never write nor zero-fill a short file.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import math
import os
import re
import shutil
import uuid
import weakref
from collections.abc import Iterable, Iterator
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

FORMAT_VERSION = 1
CHECKSUM = "sha256"  # the checksum append records (a hashlib name)
INTEGRITY_KEY = "integrity"  # the info.json entry of a record's file sizes and checksums (not in infos())
LOCK_FILE, QUARANTINE_DIR = ".lock", "quarantine"
_RESOURCE_ERRNOS = {errno.ENOMEM, errno.EMFILE, errno.ENFILE}  # the reader is out of resources, the record is fine

log = logging.getLogger(__name__)
_RECORD_NAME = re.compile(r"\d{7,}")


class DatasetError(RuntimeError):
    """A dataset folder that cannot be used (not a dataset, another format, a damaged record, another writer)."""


def _write_json(path: Path, obj, **kw) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, sort_keys=True, **kw)
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: str | Path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` through a temporary file and an atomic rename (on failure ``path`` is kept)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        _write_json(tmp, obj, indent=1)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_json(path: str | Path, what: str | None = None):
    """Parse the JSON file ``path``; :class:`DatasetError` naming it (as ``what``, default the path) if it is not JSON."""
    what = what or str(path)
    try:
        text = Path(path).read_bytes()
    except OSError as e:
        raise DatasetError(f"{what}: missing" if isinstance(e, FileNotFoundError)
                           else f"{what}: unreadable ({e.strerror or e})") from None
    try:
        return json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{what}: not valid JSON ({e})") from None


def file_digest(path: str | Path, algorithm: str = CHECKSUM) -> str:
    """The hex digest of a file's bytes (``algorithm``: a ``hashlib`` name), read in chunks."""
    h = hashlib.new(algorithm)
    with open(path, "rb") as f:
        while chunk := f.read(16 << 20):
            h.update(chunk)
    return h.hexdigest()


def record_integrity(folder: str | Path, algorithm: str = CHECKSUM) -> dict:
    """Sizes and checksums of a record folder's files (all but ``info.json``), as ``append`` stores them:
    ``{"algorithm": algorithm, "files": {relative posix path: [size in bytes, hex digest]}}``."""
    folder = Path(folder)
    files = {p.relative_to(folder).as_posix(): [p.stat().st_size, file_digest(p, algorithm)]
             for p in folder.rglob("*") if p.is_file() and p != folder / "info.json"}
    return {"algorithm": algorithm, "files": dict(sorted(files.items()))}


def _recorded_files(integrity: object) -> Iterator[tuple[str, int | None, str, tuple | None]]:
    """``(file, size, why that size, (algorithm, digest))`` of each file an ``info.json`` integrity entry records."""
    if not (isinstance(integrity, dict) and isinstance(integrity.get("files"), dict)):
        raise DatasetError(f"info.json: its {INTEGRITY_KEY!r} entry is malformed")
    if (algorithm := integrity.get("algorithm", CHECKSUM)) not in hashlib.algorithms_available:
        raise DatasetError(f"info.json: unknown checksum {algorithm!r}")
    for rel, e in integrity["files"].items():
        if not (isinstance(e, list) and len(e) == 2 and isinstance(e[0], int) and isinstance(e[1], str)):
            raise DatasetError(f"info.json: its {INTEGRITY_KEY!r} entry for {rel} is malformed")
        yield rel, e[0], f"{e[0]} when written", (algorithm, e[1])


def _memmap_files(folder: Path, rel: str = "") -> Iterator[tuple[str, int | None, str, tuple | None]]:
    """The same from a memmap's ``meta.json`` shapes and dtypes (no digest; size None: a nested tensor)."""
    meta_name = f"{rel}meta.json"
    meta = read_json(folder / meta_name, meta_name)
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_name}: not a JSON object")
    for key, e in meta.items():
        if not isinstance(e, dict):
            continue
        if e.get("type") is not None:  # a nested tensordict (or non-tensor data): a folder of its own
            yield from _memmap_files(folder, f"{rel}{key}/")
            continue
        dtype, shape = e.get("dtype"), e.get("shape")
        if dtype is None or shape is None:
            continue
        if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise DatasetError(f"{meta_name}: entry {key!r} has no valid shape ({shape!r})")
        t = getattr(torch, dtype.removeprefix("torch."), None) if isinstance(dtype, str) else None
        if not isinstance(t, torch.dtype):
            raise DatasetError(f"{meta_name}: unknown dtype {dtype!r}")
        need = None if e.get("is_nested") else math.prod(shape) * t.itemsize
        if need != 0 or (folder / f"{rel}{key}.memmap").is_file():  # tensordict writes no file for an empty tensor
            yield f"{rel}{key}.memmap", need, f"its shape {shape} of {dtype} needs {need}", None


def _check_record(folder: Path, *, checksums: bool = False, full: bool = False) -> dict:
    """The info of a sound record folder (with its integrity entry), after comparing its files' sizes with
    those recorded (or their memmap ``meta.json`` needs), parsing its JSON files (``full``) and comparing the
    checksums (``checksums``); :class:`DatasetError` saying why not."""
    if not _RECORD_NAME.fullmatch(folder.name):
        raise DatasetError("not a record (its name is not a record id)")
    if not folder.is_dir():
        raise DatasetError("not a folder")
    try:
        if not (folder / "info.json").exists():
            what = "an empty record folder" if not any(folder.iterdir()) else "a record folder left by an interrupted copy"
            raise DatasetError(f"info.json: missing ({what})")
        info = read_json(folder / "info.json", "info.json")
        if not isinstance(info, dict):
            raise DatasetError("info.json: not a JSON object")
        for rel, size, why, digest in _recorded_files(info[INTEGRITY_KEY]) if INTEGRITY_KEY in info else _memmap_files(folder):
            if not (p := folder / rel).exists():
                raise DatasetError(f"{rel}: missing")
            if size is not None and (actual := p.stat().st_size) != size:
                if rel.endswith(".json"):
                    read_json(p, rel)  # garbage is named as such
                raise DatasetError(f"{rel}: {actual} bytes, {why}")
            if checksums and digest and (d := file_digest(p, digest[0])) != digest[1]:
                raise DatasetError(f"{rel}: {digest[0]} {d[:16]}..., {digest[1][:16]}... when written")
            if full and rel.endswith(".json"):
                read_json(p, rel)
    except OSError as e:  # a file that cannot be read (permissions, I/O error)
        if e.errno in _RESOURCE_ERRNOS:
            raise
        name = os.path.relpath(e.filename, folder) if e.filename else "a file"
        raise DatasetError(f"{name}: unreadable ({e.strerror or e})") from None
    return info


def _release_lock(fd: int) -> None:
    with contextlib.suppress(OSError):
        fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


# datasets holding the writer lock: a forked child closes (never unlocks) its copies, not to keep the lock alive
_HELD_LOCKS: weakref.WeakSet = weakref.WeakSet()


def _close_locks_in_child() -> None:
    for ds in list(_HELD_LOCKS):
        if ds._lock_release is not None and (detached := ds._lock_release.detach()) is not None:
            with contextlib.suppress(OSError):
                os.close(detached[2][0])
        ds._lock_release = None
    _HELD_LOCKS.clear()


os.register_at_fork(after_in_child=_close_locks_in_child)


class TrajectoryDataset:
    """An append-only folder of trajectories (see the module docstring for the layout).

    Args:
        root: the dataset folder.
        create: make the folder if it does not exist (else :class:`DatasetError`); if False, opening writes nothing.
        meta: written to ``meta.json`` on creation; else the keys given must match the stored ones.
        lock: take the writer lock now (see :meth:`lock`).
        warn: log a warning for each damaged record the scan finds.

    Attributes:
        damaged: ``{record id: reason}`` of the damaged records, left out of :meth:`ids` / :meth:`infos`.
        quarantined: ids of the records set aside under ``quarantine/`` (never reused).

    :class:`DatasetError` if ``root`` is not a dataset, of another format or setting, or another writer holds
    the lock (``lock``).

    Examples:
        >>> import tempfile
        >>> ds = TrajectoryDataset(tempfile.mkdtemp(), meta={"camera_size": 64})
        >>> rid = ds.append(TensorDict({"action": torch.zeros(4, 8)}, []), {"object": "door:0", "round": 0})
        >>> len(ds), ds.infos()[0]["object"], ds.load(rid, checksums=True)["action"].shape, ds.damaged
        (1, 'door:0', torch.Size([4, 8]), {})
        >>> with ds.writer():  # one writer at a time
        ...     _ = ds.append(TensorDict({"action": torch.ones(4, 8)}, []), {"object": "door:0", "round": 0})
    """

    def __init__(self, root: str | Path, *, create: bool = True, meta: dict | None = None, lock: bool = False,
                 warn: bool = True):
        self.root = Path(root)
        self.records_dir, self.tmp_dir, self.quarantine_dir = (self.root / n for n in ("records", ".tmp", QUARANTINE_DIR))
        self._lock_release, self._infos, self.damaged, self.quarantined = None, {}, {}, []
        self._next, self._scanned = 0, False
        meta_path = self.root / "meta.json"
        if new := not meta_path.exists():
            if not create:
                raise DatasetError(f"{self.root} is not an actaim2 dataset (no meta.json)")
            if self.root.exists() and any(p.name not in (".tmp", "records", LOCK_FILE) for p in self.root.iterdir()):
                raise DatasetError(f"{self.root} exists, is not empty and is not an actaim2 dataset")
            self.records_dir.mkdir(parents=True, exist_ok=True)
        if lock:
            self.lock()
        try:
            if new and not meta_path.exists():  # (a writer that held the lock first may have made it)
                write_json_atomic(meta_path, {"format_version": FORMAT_VERSION, **(meta or {})})
            self.meta = read_json(meta_path)
            if not isinstance(self.meta, dict):
                raise DatasetError(f"{meta_path}: not a JSON object")
            if self.meta.get("format_version") != FORMAT_VERSION:
                raise DatasetError(f"{self.root}: dataset format {self.meta.get('format_version')}, "
                                   f"this actaim2 reads {FORMAT_VERSION}")
            for k, v in (meta or {}).items():
                if k in self.meta and self.meta[k] != v:
                    raise DatasetError(f"{self.root} was collected with {k}={self.meta[k]!r}, not {v!r}; "
                                       "use another folder")
            if create:
                self.records_dir.mkdir(exist_ok=True)
                if self.tmp_dir.exists() and not self.locked:  # half-written records, if no writer is at work
                    with contextlib.suppress(DatasetError, OSError), self.writer():
                        pass  # (the lock removes .tmp)
        except BaseException:
            self.unlock()
            raise
        self._scan(warn=warn)
        self._scanned = True

    def _scan(self, *, warn: bool = True) -> None:
        """Read the records not seen yet (all of them at first; those of other writers since, on :meth:`lock`)."""
        names = sorted((p.name for p in self.records_dir.iterdir()), key=lambda n: (len(n), n)) \
            if self.records_dir.is_dir() else []
        for name in (n for n in names if n not in self._infos and n not in self.damaged):
            try:
                info = _check_record(self.records_dir / name)
            except DatasetError as e:
                self.damaged[name] = str(e)
                if warn:
                    log.warning("%s: skipping damaged record %s: %s", self.root, name, e)
            else:
                self._infos[name] = {"id": name, **{k: v for k, v in info.items() if k != INTEGRITY_KEY}}
        if self.quarantine_dir.is_dir():
            self.quarantined = sorted(p.name for p in self.quarantine_dir.iterdir() if p.suffix != ".reason")
        used = [int(m[0]) for n in (*names, *self.quarantined) if (m := _RECORD_NAME.match(n))]
        self._next = max(used, default=-1) + 1

    def __len__(self) -> int:
        return len(self._infos)

    def ids(self) -> list[str]:
        """Ids of the sound records in write order."""
        return list(self._infos)

    def infos(self, **match) -> list[dict]:
        """Metadata of every sound record (in write order), optionally those whose fields equal ``match``."""
        return [r for r in self._infos.values() if all(r.get(k) == v for k, v in match.items())]

    def _damage(self, record_id: str, reason: str) -> DatasetError:
        self._infos.pop(record_id, None)
        self.damaged[record_id] = reason
        return DatasetError(f"record {record_id} of {self.root} is damaged: {reason}")

    def load(self, record_id: str, *, checksums: bool = False) -> TensorDict:
        """One record as a memory-mapped, read-only (copy-on-write) TensorDict with batch size ``[]``, after
        checking its files (sizes and JSON files; ``checksums``: also the checksums recorded at write time).
        KeyError if there is no such record; :class:`DatasetError` (naming the record, the file and the
        problem) if it is damaged: it then moves to :attr:`damaged`."""
        if record_id in self.damaged:
            raise self._damage(record_id, self.damaged[record_id])
        if record_id not in self._infos:
            raise KeyError(f"no record {record_id!r} in {self.root}")
        try:
            _check_record(path := self.records_dir / record_id, checksums=checksums, full=True)
            return TensorDict.load_memmap(path, mode="r")
        except DatasetError as e:
            raise self._damage(record_id, str(e)) from None
        except (OSError, RuntimeError, ValueError, KeyError, TypeError) as e:  # changed since the check
            if isinstance(e, OSError) and e.errno in _RESOURCE_ERRNOS:  # the reader is out of maps or memory
                raise
            raise self._damage(record_id, f"unreadable by tensordict ({type(e).__name__}: {e})") from None

    def stack(self, record_ids: Iterable[str], select: Iterable | None = None, *, checksums: bool = False) -> TensorDict:
        """Load records (see :meth:`load`) into one TensorDict ``[len(ids)]`` (``select``: keys to keep,
        default all); ValueError if there are none."""
        keys = None if select is None else list(select)
        tds = []
        for rid in record_ids:  # copied one at a time: no more than one record's files mapped at once
            td = self.load(rid, checksums=checksums)
            tds.append((td.select(*keys) if keys is not None else td).clone())
            del td
        if not tds:
            raise ValueError("no records to stack")
        return torch.stack(tds)

    def verify(self, *, checksums: bool = False) -> dict[str, str]:
        """Check every record again as :meth:`load` does (``checksums``: also the checksums); those found
        damaged move to :attr:`damaged`. Returns ``{record id: reason}`` of every damaged record (a copy)."""
        for rid in list(self._infos):
            try:
                _check_record(self.records_dir / rid, checksums=checksums, full=True)
            except DatasetError as e:
                self._damage(rid, str(e))
        return dict(self.damaged)

    @property
    def state(self) -> dict:
        """The collection loop's saved state (``{}`` before the first save); :class:`DatasetError` if damaged."""
        p = self.root / "state.json"
        st = read_json(p) if p.exists() else {}
        if not isinstance(st, dict):
            raise DatasetError(f"{p}: not a JSON object")
        return st

    def success_test(self):
        """``passed(info) -> bool``: whether a record passed the visual success filter (the ids stored under
        the part rule, else the object's calibrated threshold, else the dataset's; none before calibration)."""
        st = self.state
        if st.get("success_rule") == "part" and "passed" in st:
            ids = set(st["passed"])
            return lambda info: info["id"] in ids
        per_object, default = st.get("thresholds", {}), st.get("threshold")

        def passed(info: dict) -> bool:
            t = per_object.get(info["object"], default)
            return t is not None and info["score"] >= t

        return passed

    @property
    def locked(self) -> bool:
        """Whether this object holds the writer lock."""
        return self._lock_release is not None

    def _flock(self) -> int:
        """A descriptor of ``ROOT/.lock`` holding an exclusive ``flock``; :class:`DatasetError` if another holds it."""
        path = self.root / LOCK_FILE
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise DatasetError(f"cannot open {path} to lock {self.root} for writing: {e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            os.close(fd)
            raise DatasetError(f"another writer (pid {holder or '?'}) holds {path}: one collection at a time "
                               f"may write to {self.root}") from None
        except OSError as e:
            os.close(fd)
            raise DatasetError(f"cannot lock {path} ({e.strerror or e}): is {self.root} on a file system "
                               "without flock?") from None
        except BaseException:
            os.close(fd)
            raise
        return fd

    def lock(self) -> None:
        """Take the writer lock (``fcntl.flock`` on ``ROOT/.lock``; nothing if held), remove ``.tmp``'s half-written
        records, read those other writers added. Released by :meth:`unlock`, garbage collection or the process's
        death (a killed writer's never blocks); :class:`DatasetError` naming the holder's pid if another holds it."""
        if self._lock_release is not None:
            return
        fd = self._flock()
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_release = weakref.finalize(self, _release_lock, fd)
        _HELD_LOCKS.add(self)
        shutil.rmtree(self.tmp_dir, ignore_errors=True)  # half-written records of a killed writer
        if self._scanned:  # records another writer added since the scan
            self._scan()

    def unlock(self) -> None:
        """Release the writer lock (nothing if this object does not hold it)."""
        release, self._lock_release = self._lock_release, None
        _HELD_LOCKS.discard(self)
        if release is not None:
            release()

    @contextlib.contextmanager
    def writer(self) -> Iterator[TrajectoryDataset]:
        """``with ds.writer():`` holds the writer lock for the block (a lock held before stays held)."""
        took = not self.locked
        self.lock()
        try:
            yield self
        finally:
            if took:
                self.unlock()

    def _check_no_other_writer(self) -> None:
        """For a writer without the lock: refuse if another holds it (takes and drops it at once)."""
        if self._lock_release is None:
            _release_lock(self._flock())

    def save_state(self, state: dict) -> None:
        """Replace ``state.json`` atomically with ``state``; :class:`DatasetError` if another writer holds the lock."""
        self._check_no_other_writer()
        write_json_atomic(self.root / "state.json", state)

    def append(self, record: TensorDictBase, info: dict) -> str:
        """Write one trajectory (batch size ``[]``) and its metadata ``info`` (JSON-serialisable; ``"id"`` and
        ``"integrity"`` are the dataset's) atomically, with its files' sizes and checksums; returns its id, one
        past the largest ever used here. A failed write leaves nothing. ValueError for a batch or a reserved
        key; :class:`DatasetError` if another writer holds the lock or wrote this id."""
        if record.batch_dims != 0:
            raise ValueError(f"append takes one trajectory (batch size []), got batch size {list(record.batch_size)}")
        if reserved := {"id", INTEGRITY_KEY} & set(info):
            raise ValueError(f"info keys {sorted(reserved)} are the dataset's own")
        self._check_no_other_writer()
        rid = f"{self._next:07d}"
        final = self.records_dir / rid
        if final.exists():  # another writer got here: the folder is not ours alone
            raise DatasetError(f"record {final} already exists: is another collection writing to {self.root}?")
        self.tmp_dir.mkdir(exist_ok=True)
        tmp = self.tmp_dir / f"{rid}-{uuid.uuid4().hex}"
        try:
            record.detach().cpu().memmap(prefix=tmp)
            _write_json(tmp / "info.json", {**info, INTEGRITY_KEY: record_integrity(tmp)})
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._next += 1
        self._infos[rid] = {"id": rid, **info}
        return rid

    def quarantine(self, record_ids: Iterable[str] | None = None) -> list[str]:
        """Move damaged records (default: all of :attr:`damaged`; KeyError for others) into ``ROOT/quarantine/``,
        each with an ``ID.reason`` note, under the writer lock; returns the ids moved (never reused)."""
        ids = list(self.damaged) if record_ids is None else list(record_ids)
        if unknown := [i for i in ids if i not in self.damaged]:
            raise KeyError(f"not damaged records of {self.root}: {unknown}")
        with self.writer():
            self.quarantine_dir.mkdir(exist_ok=True)
            for rid in ids:
                dest = self.quarantine_dir / rid
                if dest.exists() or (self.quarantine_dir / f"{rid}.reason").exists():
                    dest = self.quarantine_dir / f"{rid}-{uuid.uuid4().hex[:8]}"
                (dest.parent / f"{dest.name}.reason").write_text(self.damaged[rid] + "\n")
                os.rename(self.records_dir / rid, dest)
                del self.damaged[rid]
                self.quarantined.append(dest.name)
        return ids


def verify_dataset(root: str | Path, *, checksums: bool = False, quarantine: bool = False) -> dict:
    """Check every record of a dataset (``checksums``: also the checksums); ``quarantine``: move the damaged
    ones into ``ROOT/quarantine/`` (under the writer lock), so that the dataset reopens with none.

    Returns ``{"root", "records" (sound records), "damaged" ({id: reason}), "quarantined" (ids moved now),
    "problems" (damaged dataset files, e.g. ``state.json``), "checksums", "ok"}`` (``ok``: nothing was found
    damaged). :class:`DatasetError` if ``root`` is not a readable dataset or another writer holds the lock."""
    ds = TrajectoryDataset(root, create=False, warn=False)
    damaged = ds.verify(checksums=checksums)
    problems = []
    try:
        _ = ds.state
    except DatasetError as e:
        problems.append(str(e))
    moved = ds.quarantine() if quarantine and damaged else []
    return {"root": str(ds.root), "records": len(ds), "damaged": damaged, "quarantined": moved,
            "problems": problems, "checksums": checksums, "ok": not damaged and not problems}
