"""ActAIM2's trajectory dataset on disk: atomic, append-only, resumable, checked.

Layout of a dataset folder::

    DIR/meta.json              how the data was collected (objects, cameras, encoder, ...)
    DIR/state.json             the collection loop's state (success threshold, rounds)
    DIR/records/0000000/       one trajectory: a tensordict memmap ...
    DIR/records/0000000/info.json   ... and its metadata (object, sampler, round, score, ...)
    DIR/.tmp/                  records being written (never read; removed by the next writer)
    DIR/.lock                  the writer's lock (an ``fcntl.flock``; see :meth:`TrajectoryDataset.lock`)
    DIR/quarantine/            damaged records set aside (see :func:`verify_dataset`)

A record is written whole into ``.tmp`` and then renamed into ``records/``;
a rename is atomic, so a record is either entirely there or not there at all,
whatever kills the writer. JSON files are replaced the same way. Nothing is
ever rewritten in place, so a killed collection loses at most the trajectory
it was executing, and resuming never duplicates one (the loop derives its
progress from the records present).

Each record holds the trajectory's O (``obs_init``, ``obs_keyposes``,
``obs_final``: camera keys), a (``action`` ``[4, 8]``), z (``task_embedding``,
``obs_features``, ``success_score``), the primitive's report and the
validation-only ground truth; ``info.json`` holds ``object``, ``sampler``,
``round``, ``cluster`` (the GMM cluster that proposed it, or -1), the score and,
under ``"validation"``, the ground-truth joint changes.

Integrity: ``info.json`` also keeps, under ``"integrity"``, the size and the
SHA-256 of every other file of the record, taken when it was written (so
``sha256sum`` checks a file by hand). Opening a dataset checks every record's
file sizes (records written before this against the shapes and dtypes of their
memmap ``meta.json``); :meth:`TrajectoryDataset.load` checks them again and,
on request, the checksums. A damaged record is set aside, never fatal to the
rest: the scan logs one warning per damaged record (logger
``actaim2.collectors.dataset``) and lists it in
:attr:`TrajectoryDataset.damaged`; loading it raises :class:`DatasetError`
naming the record, the file and the problem. Loads never write: the files are
mapped read-only (copy-on-write), and a file shorter than its shape is an
error, never zero-filled.
"""

from __future__ import annotations

import contextlib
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

try:  # how tensordict names a key's file (identity for plain names)
    from tensordict._utils_key_json import _encode_key_for_filesystem
except ImportError:  # pragma: no cover - other tensordict versions
    def _encode_key_for_filesystem(key: str, *, robust: bool = True) -> str:
        return key

FORMAT_VERSION = 1
CHECKSUM = "sha256"
"""The checksum :meth:`TrajectoryDataset.append` records (``hashlib`` name)."""
INTEGRITY_KEY = "integrity"
"""The ``info.json`` entry that holds a record's file sizes and checksums (not part of :meth:`~TrajectoryDataset.infos`)."""
LOCK_FILE = ".lock"
QUARANTINE_DIR = "quarantine"

log = logging.getLogger(__name__)

_RECORD_NAME = re.compile(r"\d{7,}")
_LEADING_ID = re.compile(r"^(\d{7,})")
_CHUNK = 16 << 20


class DatasetError(RuntimeError):
    """A dataset folder that cannot be used (not a dataset, another format, a damaged record, another writer)."""


class _Damage(Exception):
    """Why a record is damaged (one line naming the file, relative to the record's folder)."""


def write_json_atomic(path: str | Path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` through a temporary file and an atomic rename.

    If anything fails (the disk is full, the rename raises) the temporary file is removed and
    ``path`` keeps its old content.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_json(path: str | Path, what: str | None = None):
    """Parse the JSON file ``path``; :class:`DatasetError` naming it (as ``what``, default the path) if it is not JSON."""
    path = Path(path)
    try:
        return _read_json(path, what or str(path))
    except _Damage as e:
        raise DatasetError(str(e)) from None


def _read_json(path: Path, name: str):
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise _Damage(f"{name}: missing") from None
    except OSError as e:
        raise _Damage(f"{name}: unreadable ({e.strerror or e})") from None
    try:
        return json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _Damage(f"{name}: not valid JSON ({e})") from None


def file_digest(path: str | Path, algorithm: str = CHECKSUM) -> str:
    """The hex digest of a file's bytes (``algorithm``: a ``hashlib`` name); a large file is read in chunks."""
    h = hashlib.new(algorithm)
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size <= _CHUNK:
            h.update(f.read())
        else:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
    return h.hexdigest()


def record_integrity(folder: str | Path, algorithm: str = CHECKSUM) -> dict:
    """Sizes and checksums of the files of a record folder (all but ``info.json``), as ``append`` stores them.

    Returns:
        ``{"algorithm": algorithm, "files": {relative posix path: [size in bytes, hex digest]}}``.
    """
    folder = Path(folder)
    files = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        rel_dir = Path(dirpath).relative_to(folder).as_posix()
        for name in sorted(filenames):
            rel = name if rel_dir == "." else f"{rel_dir}/{name}"
            if rel != "info.json":
                p = os.path.join(dirpath, name)
                files[rel] = [os.stat(p).st_size, file_digest(p, algorithm)]
    return {"algorithm": algorithm, "files": dict(sorted(files.items()))}


_ITEMSIZE: dict[str, int] = {}


def _itemsize(dtype: object, where: str) -> int:
    if dtype not in _ITEMSIZE:
        t = getattr(torch, str(dtype).removeprefix("torch."), None) if isinstance(dtype, str) else None
        if not isinstance(t, torch.dtype):
            raise _Damage(f"{where}: unknown dtype {dtype!r}")
        _ITEMSIZE[dtype] = torch.empty((), dtype=t).element_size()
    return _ITEMSIZE[dtype]


def _check_memmap_layout(folder: Path, rel: str = "") -> None:
    """Check that the files of a tensordict memmap folder have the sizes its ``meta.json`` shapes and dtypes need."""
    meta_name = f"{rel}meta.json"
    meta = _read_json(folder / meta_name, meta_name)
    if not isinstance(meta, dict):
        raise _Damage(f"{meta_name}: not a JSON object")
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        names = dict.fromkeys((_encode_key_for_filesystem(key), key))  # tensordict's name, then the legacy one
        if entry.get("type") is not None:  # a nested tensordict (or non-tensor data): a folder of its own
            sub = next((n for n in names if (folder / rel / n / "meta.json").is_file()), None)
            if sub is None:
                raise _Damage(f"{rel}{next(iter(names))}/meta.json: missing")
            _check_memmap_layout(folder, f"{rel}{sub}/")
            continue
        dtype, shape = entry.get("dtype"), entry.get("shape")
        if dtype is None or shape is None:
            continue
        name = next((n for n in names if (folder / rel / f"{n}.memmap").is_file()), None)
        if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise _Damage(f"{meta_name}: entry {key!r} has no valid shape ({shape!r})")
        numel = math.prod(shape)
        if name is None:
            if numel == 0 and not entry.get("is_nested"):
                continue  # tensordict writes no file for an empty tensor
            raise _Damage(f"{rel}{next(iter(names))}.memmap: missing")
        if entry.get("is_nested"):
            continue  # the shape is that of the shapes: the sizes are in another file
        fname = f"{rel}{name}.memmap"
        size = (folder / fname).stat().st_size
        need = numel * _itemsize(dtype, meta_name)
        if size != need:
            raise _Damage(f"{fname}: {size} bytes, its shape {shape} of {dtype} needs {need}")


def _check_integrity(folder: Path, integrity: object, *, checksums: bool) -> None:
    """Check the files of a record against the sizes (and, with ``checksums``, the digests) recorded at write time."""
    if not (isinstance(integrity, dict) and isinstance(integrity.get("files"), dict)):
        raise _Damage(f"info.json: its {INTEGRITY_KEY!r} entry is malformed")
    algorithm = integrity.get("algorithm", CHECKSUM)
    if algorithm not in hashlib.algorithms_available:
        raise _Damage(f"info.json: unknown checksum {algorithm!r}")
    for rel, entry in integrity["files"].items():
        if not (isinstance(entry, list) and len(entry) == 2 and isinstance(entry[0], int) and isinstance(entry[1], str)):
            raise _Damage(f"info.json: its {INTEGRITY_KEY!r} entry for {rel} is malformed")
        p = folder / rel
        try:
            size = p.stat().st_size
        except FileNotFoundError:
            raise _Damage(f"{rel}: missing") from None
        if size != entry[0]:
            if rel.endswith(".json"):
                _read_json(p, rel)  # garbage is named as such
            raise _Damage(f"{rel}: {size} bytes, {entry[0]} when written")
        if checksums:
            digest = file_digest(p, algorithm)
            if digest != entry[1]:
                raise _Damage(f"{rel}: {algorithm} {digest[:16]}..., {entry[1][:16]}... when written")


def _check_record(folder: Path, *, checksums: bool = False, layout: bool = False) -> dict:
    """The info of a sound record folder (with its integrity entry); :class:`_Damage` saying why not.

    Checks the sizes (recorded ones, or else those the memmap's ``meta.json`` needs), the layout
    (``layout``: the memmap's ``meta.json`` files parse and fit the files; always for old records)
    and the checksums (``checksums``).
    """
    if not _RECORD_NAME.fullmatch(folder.name):
        raise _Damage("not a record (its name is not a record id)")
    if not folder.is_dir():
        raise _Damage("not a folder")
    try:
        if not (folder / "info.json").exists():
            what = "an empty record folder" if not any(folder.iterdir()) else "a record folder left by an interrupted copy"
            raise _Damage(f"info.json: missing ({what})")
        info = _read_json(folder / "info.json", "info.json")
        if not isinstance(info, dict):
            raise _Damage("info.json: not a JSON object")
        if INTEGRITY_KEY in info:
            _check_integrity(folder, info[INTEGRITY_KEY], checksums=checksums)
        if layout or INTEGRITY_KEY not in info:
            _check_memmap_layout(folder)
    except OSError as e:  # a file that cannot be read (permissions, I/O error)
        name = Path(e.filename).relative_to(folder).as_posix() if e.filename and Path(e.filename).is_relative_to(folder) \
            else "a file"
        raise _Damage(f"{name}: unreadable ({e.strerror or e})") from None
    return info


def _id_number(name: str) -> int | None:
    m = _LEADING_ID.match(name)
    return int(m.group(1)) if m else None


def _release_lock(fd: int) -> None:
    with contextlib.suppress(OSError):
        fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


# datasets holding the writer lock: a forked child closes its copy of the descriptor (without
# unlocking, which would release the parent's lock), so that it does not keep the lock alive
_HELD_LOCKS: weakref.WeakSet = weakref.WeakSet()


def _close_locks_in_child() -> None:
    for ds in list(_HELD_LOCKS):
        detached = ds._lock_release.detach() if ds._lock_release is not None else None
        if detached is not None:
            with contextlib.suppress(OSError):
                os.close(detached[2][0])
        ds._lock_release = None
    _HELD_LOCKS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_locks_in_child)


class TrajectoryDataset:
    """An append-only folder of trajectories (see the module docstring for the layout).

    Opening scans the records: a damaged one is left out of :meth:`ids` / :meth:`infos`, logged once
    (a warning of logger ``actaim2.collectors.dataset``) and kept in :attr:`damaged`.

    Args:
        root: the dataset folder.
        create: make the folder when it does not exist (else :class:`DatasetError`). With
            ``create=False`` opening writes nothing.
        meta: written to ``meta.json`` when the dataset is created; when it exists,
            the keys given must match the stored ones (one dataset, one setting).
        lock: take the writer lock now (see :meth:`lock`); :class:`DatasetError` if another writer holds it.
        warn: log a warning for each damaged record the scan finds.

    Attributes:
        damaged: ``{record id: reason}`` of the damaged records (the reason names the file and the problem).
        quarantined: ids of the records set aside under ``quarantine/`` (never reused).

    Raises:
        DatasetError: not a dataset, another format or setting, an unreadable ``meta.json``, or (``lock``)
            another writer.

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
        self.records_dir = self.root / "records"
        self.tmp_dir = self.root / ".tmp"
        self.quarantine_dir = self.root / QUARANTINE_DIR
        self._lock_release = None
        self._infos: dict[str, dict] = {}
        self.damaged: dict[str, str] = {}
        self.quarantined: list[str] = []
        self._next = 0
        self._scanned = False
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            if not create:
                raise DatasetError(f"{self.root} is not an actaim2 dataset (no meta.json)")
            allowed = (".tmp", "records", LOCK_FILE)
            if self.root.exists() and any(p.name not in allowed for p in self.root.iterdir()):
                raise DatasetError(f"{self.root} exists, is not empty and is not an actaim2 dataset")
            self.records_dir.mkdir(parents=True, exist_ok=True)
            if lock:
                self.lock()
            if not meta_path.exists():  # (a writer that held the lock first may have made it)
                write_json_atomic(meta_path, {"format_version": FORMAT_VERSION, **(meta or {})})
        elif lock:
            self.lock()
        try:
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
                self._clean_tmp()
        except BaseException:
            self.unlock()
            raise
        self._scan(warn=warn)
        self._scanned = True

    # --- reading -----------------------------------------------------------------------
    def _scan(self, *, warn: bool = True) -> None:
        """Read the records not seen yet (all of them at first; those of other writers since, on :meth:`lock`)."""
        names = sorted((p.name for p in self.records_dir.iterdir()), key=lambda n: (len(n), n)) \
            if self.records_dir.is_dir() else []
        for name in names:
            if name in self._infos or name in self.damaged:
                continue
            try:
                info = _check_record(self.records_dir / name)
            except _Damage as e:
                self.damaged[name] = str(e)
                if warn:
                    log.warning("%s: skipping damaged record %s: %s", self.root, name, e)
                continue
            info.pop(INTEGRITY_KEY, None)
            self._infos[name] = {"id": name, **info}
        if self.quarantine_dir.is_dir():
            self.quarantined = sorted(p.name for p in self.quarantine_dir.iterdir() if p.suffix != ".reason")
        numbers = [n for n in map(_id_number, [*names, *self.quarantined]) if n is not None]
        self._next = max(numbers, default=-1) + 1

    def __len__(self) -> int:
        return len(self._infos)

    def ids(self) -> list[str]:
        """Ids of the sound records in write order (the scan reads them sorted; appends come in order)."""
        return list(self._infos)

    def infos(self, **match) -> list[dict]:
        """Metadata of every sound record (in write order), optionally those whose fields equal ``match``."""
        return [r for r in self._infos.values() if all(r.get(k) == v for k, v in match.items())]

    def _damage(self, record_id: str, reason: str) -> DatasetError:
        self._infos.pop(record_id, None)
        self.damaged[record_id] = reason
        return DatasetError(f"record {record_id} of {self.root} is damaged: {reason}")

    def load(self, record_id: str, *, checksums: bool = False) -> TensorDict:
        """One record as a memory-mapped, read-only (copy-on-write) TensorDict with batch size ``[]``.

        The files' sizes are checked first (against those recorded at write time and those the memmap's
        ``meta.json`` shapes and dtypes need); loading never changes a file.

        Args:
            record_id: an id of :meth:`ids`.
            checksums: also compare each file's checksum with the one recorded at write time (reads the
                whole record; records written before checksums were recorded have none to compare).

        Raises:
            KeyError: no such record.
            DatasetError: the record is damaged (the message names the record, the file and the problem);
                it then moves to :attr:`damaged`.
        """
        if record_id in self.damaged:
            raise DatasetError(f"record {record_id} of {self.root} is damaged: {self.damaged[record_id]}")
        if record_id not in self._infos:
            raise KeyError(f"no record {record_id!r} in {self.root}")
        path = self.records_dir / record_id
        try:
            _check_record(path, checksums=checksums, layout=True)
        except _Damage as e:
            raise self._damage(record_id, str(e)) from None
        try:
            return TensorDict.load_memmap(path, mode="r")
        except (OSError, RuntimeError, ValueError, KeyError, TypeError) as e:  # changed since the check
            raise self._damage(record_id, f"unreadable by tensordict ({type(e).__name__}: {e})") from None

    def stack(self, record_ids: Iterable[str], select: Iterable | None = None, *,
              checksums: bool = False) -> TensorDict:
        """Load records into one TensorDict ``[len(ids)]`` (``select``: keys to keep, default all).

        Raises:
            DatasetError: one of them is damaged (see :meth:`load`).
            ValueError: no ids.
        """
        tds = []
        for rid in record_ids:
            td = self.load(rid, checksums=checksums)
            tds.append((td.select(*select) if select is not None else td).clone())
        if not tds:
            raise ValueError("no records to stack")
        return torch.stack(tds)

    def verify(self, *, checksums: bool = False) -> dict[str, str]:
        """Check every record again (sizes, the memmaps' ``meta.json``, optionally the checksums).

        Records found damaged leave :meth:`ids` / :meth:`infos` for :attr:`damaged`.

        Args:
            checksums: also compare every file's checksum with the one recorded at write time.

        Returns:
            ``{record id: reason}`` of every damaged record (:attr:`damaged`, a copy).
        """
        for rid in list(self._infos):
            try:
                _check_record(self.records_dir / rid, checksums=checksums, layout=True)
            except _Damage as e:
                self._damage(rid, str(e))
        return dict(self.damaged)

    @property
    def state(self) -> dict:
        """The collection loop's saved state (``{}`` before the first save).

        Raises:
            DatasetError: ``state.json`` is not a JSON object (the message names the file).
        """
        p = self.root / "state.json"
        if not p.exists():
            return {}
        st = read_json(p)
        if not isinstance(st, dict):
            raise DatasetError(f"{p}: not a JSON object")
        return st

    def success_test(self):
        """``passed(info) -> bool``: whether a record passed the visual success filter.

        A dataset collected with the part rule (``success_rule: "part"`` in its state)
        stores the ids that passed; otherwise each object's own calibrated threshold
        applies, else the dataset's. With no calibration yet nothing passes. The
        state is read once, when this is called.
        """
        st = self.state
        if st.get("success_rule") == "part" and "passed" in st:
            ids = set(st["passed"])
            return lambda info: info["id"] in ids
        per_object, default = st.get("thresholds", {}), st.get("threshold")

        def passed(info: dict) -> bool:
            t = per_object.get(info["object"], default)
            return t is not None and info["score"] >= t

        return passed

    # --- the writer's lock ---------------------------------------------------------------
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
        except BaseException:
            os.close(fd)
            raise
        return fd

    def lock(self) -> None:
        """Take the writer lock (``fcntl.flock`` on ``ROOT/.lock``), so that no other writer can append.

        The lock is released by :meth:`unlock`, when this object is garbage-collected, and by the
        kernel when the process dies (a lock left by a killed process never blocks). Readers do not
        lock. Taking it also removes the half-written records a killed writer left in ``.tmp`` and
        reads the records other writers added since this object was opened. Calling it again while
        holding the lock does nothing.

        Raises:
            DatasetError: another writer (another process, or another object of this one) holds the
                lock; the message names the root and the holder's pid.
        """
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
        """``with ds.writer():`` holds the writer lock for the block (see :meth:`lock`).

        Releases it at the end only if the block took it (a lock already held stays held).

        Raises:
            DatasetError: another writer holds the lock.
        """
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

    def _clean_tmp(self) -> None:
        """Remove ``.tmp`` (half-written records) if no writer is at work."""
        if self.tmp_dir.exists() and self._lock_release is None:
            with contextlib.suppress(DatasetError, OSError):
                self.lock()  # (removes .tmp)
                self.unlock()

    # --- writing -----------------------------------------------------------------------
    def save_state(self, state: dict) -> None:
        """Replace ``state.json`` atomically with ``state``.

        Raises:
            DatasetError: another writer holds the lock.
        """
        self._check_no_other_writer()
        write_json_atomic(self.root / "state.json", state)

    def append(self, record: TensorDictBase, info: dict) -> str:
        """Write one trajectory atomically, with its files' sizes and checksums; returns its id.

        Its id is one past the largest id ever used here (damaged and quarantined records included).
        If the write fails, nothing of it is left and the dataset is as before.

        Args:
            record: one trajectory (batch size ``[]``).
            info: its metadata, JSON-serialisable (``"id"`` and ``"integrity"`` are the dataset's).

        Raises:
            ValueError: ``record`` is a batch, or ``info`` uses a reserved key.
            DatasetError: another writer holds the lock, or wrote this id.
        """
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
            integrity = record_integrity(tmp)
            with open(tmp / "info.json", "w") as f:
                json.dump({**info, INTEGRITY_KEY: integrity}, f, sort_keys=True)
                f.flush()
                os.fsync(f.fileno())
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._next += 1
        self._infos[rid] = {"id": rid, **info}
        return rid

    def quarantine(self, record_ids: Iterable[str] | None = None) -> list[str]:
        """Move damaged records into ``ROOT/quarantine/`` (atomic renames), each with a ``ID.reason`` note.

        Holds the writer lock while it moves them (takes it if this object does not hold it). Their ids
        are not reused.

        Args:
            record_ids: ids of :attr:`damaged` to move (default: all of them).

        Returns:
            The ids moved.

        Raises:
            KeyError: an id that is not in :attr:`damaged`.
            DatasetError: another writer holds the lock.
        """
        ids = list(self.damaged) if record_ids is None else list(record_ids)
        if unknown := [i for i in ids if i not in self.damaged]:
            raise KeyError(f"not damaged records of {self.root}: {unknown}")
        moved = []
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
                moved.append(rid)
        return moved


def verify_dataset(root: str | Path, *, checksums: bool = False, quarantine: bool = False) -> dict:
    """Check every record of a dataset; optionally move the damaged ones into ``ROOT/quarantine/``.

    Logs nothing itself (the report says it all). With ``quarantine``, holds the writer lock while
    moving, so it refuses while a collection writes to ``root``.

    Args:
        root: the dataset folder.
        checksums: also compare every file's checksum with the one recorded at write time.
        quarantine: move the damaged records away, so that the dataset reopens with none.

    Returns:
        ``{"root", "records" (sound records), "damaged" ({id: reason}), "quarantined" (ids moved now),
        "problems" (dataset files that are damaged, e.g. ``state.json``), "checksums", "ok"}``;
        ``ok`` is whether nothing was found damaged (before any quarantine).

    Raises:
        DatasetError: ``root`` is not a readable dataset (no or a damaged ``meta.json``), or (``quarantine``)
            another writer holds the lock.
    """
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
