"""ActAIM2's trajectory dataset on disk: atomic, append-only, resumable.

Layout of a dataset folder::

    DIR/meta.json              how the data was collected (objects, cameras, encoder, ...)
    DIR/state.json             the collection loop's state (success threshold, rounds)
    DIR/records/0000000/       one trajectory: a tensordict memmap ...
    DIR/records/0000000/info.json   ... and its metadata (object, sampler, round, score, ...)
    DIR/.tmp/                  records being written (never read; removed on open)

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
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterable
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

FORMAT_VERSION = 1


def write_json_atomic(path: str | Path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class DatasetError(RuntimeError):
    """A dataset folder that cannot be used (not a dataset, another format, a broken record)."""


class TrajectoryDataset:
    """An append-only folder of trajectories (see the module docstring for the layout).

    Args:
        root: the dataset folder.
        create: make the folder when it does not exist (else :class:`DatasetError`).
        meta: written to ``meta.json`` when the dataset is created; when it exists,
            the keys given must match the stored ones (one dataset, one setting).

    Examples:
        >>> import tempfile
        >>> ds = TrajectoryDataset(tempfile.mkdtemp(), meta={"camera_size": 64})
        >>> rid = ds.append(TensorDict({"action": torch.zeros(4, 8)}, []), {"object": "door:0", "round": 0})
        >>> len(ds), ds.infos()[0]["object"], ds.load(rid)["action"].shape
        (1, 'door:0', torch.Size([4, 8]))
    """

    def __init__(self, root: str | Path, *, create: bool = True, meta: dict | None = None):
        self.root = Path(root)
        self.records_dir = self.root / "records"
        self.tmp_dir = self.root / ".tmp"
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            if not create:
                raise DatasetError(f"{self.root} is not an actaim2 dataset (no meta.json)")
            if self.root.exists() and any(p.name not in (".tmp", "records") for p in self.root.iterdir()):
                raise DatasetError(f"{self.root} exists, is not empty and is not an actaim2 dataset")
            self.records_dir.mkdir(parents=True, exist_ok=True)
            write_json_atomic(meta_path, {"format_version": FORMAT_VERSION, **(meta or {})})
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{self.root}: dataset format {self.meta.get('format_version')}, "
                               f"this actaim2 reads {FORMAT_VERSION}")
        for k, v in (meta or {}).items():
            if k in self.meta and self.meta[k] != v:
                raise DatasetError(f"{self.root} was collected with {k}={self.meta[k]!r}, not {v!r}; "
                                   "use another folder")
        self.records_dir.mkdir(exist_ok=True)
        shutil.rmtree(self.tmp_dir, ignore_errors=True)  # half-written records of a killed writer
        self._infos: dict[str, dict] = {}
        self._scan()

    # --- reading -----------------------------------------------------------------------
    def _scan(self) -> None:
        for d in sorted(self.records_dir.iterdir()):
            if d.name not in self._infos:
                info = d / "info.json"
                if not info.exists():
                    raise DatasetError(f"record {d} has no info.json (not written by TrajectoryDataset)")
                self._infos[d.name] = {"id": d.name, **json.loads(info.read_text())}

    def __len__(self) -> int:
        return len(self._infos)

    def ids(self) -> list[str]:
        """Record ids in write order (the scan reads them sorted; appends come in order)."""
        return list(self._infos)

    def infos(self, **match) -> list[dict]:
        """Metadata of every record (in write order), optionally those whose fields equal ``match``."""
        return [r for r in self._infos.values() if all(r.get(k) == v for k, v in match.items())]

    def load(self, record_id: str) -> TensorDict:
        """One record as a (memory-mapped, read-only) TensorDict with batch size ``[]``."""
        path = self.records_dir / record_id
        if record_id not in self._infos:
            raise KeyError(f"no record {record_id!r} in {self.root}")
        return TensorDict.load_memmap(path)

    def stack(self, record_ids: Iterable[str], select: Iterable | None = None) -> TensorDict:
        """Load records into one TensorDict ``[len(ids)]`` (``select``: keys to keep, default all)."""
        tds = []
        for rid in record_ids:
            td = self.load(rid)
            tds.append((td.select(*select) if select is not None else td).clone())
        if not tds:
            raise ValueError("no records to stack")
        return torch.stack(tds)

    @property
    def state(self) -> dict:
        """The collection loop's saved state (``{}`` before the first save)."""
        p = self.root / "state.json"
        return json.loads(p.read_text()) if p.exists() else {}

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

    def save_state(self, state: dict) -> None:
        write_json_atomic(self.root / "state.json", state)

    # --- writing -----------------------------------------------------------------------
    def append(self, record: TensorDictBase, info: dict) -> str:
        """Write one trajectory atomically; returns its id.

        ``record`` has batch size ``[]``; ``info`` must be JSON-serialisable.
        """
        if record.batch_dims != 0:
            raise ValueError(f"append takes one trajectory (batch size []), got batch size {list(record.batch_size)}")
        rid = f"{len(self._infos):07d}"
        final = self.records_dir / rid
        if final.exists():  # another writer got here: the folder is not ours alone
            raise DatasetError(f"record {final} already exists: is another collection writing to {self.root}?")
        self.tmp_dir.mkdir(exist_ok=True)
        tmp = self.tmp_dir / f"{rid}-{uuid.uuid4().hex}"
        record.detach().cpu().memmap(prefix=tmp)
        with open(tmp / "info.json", "w") as f:
            json.dump(info, f, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.rename(tmp, final)
        self._infos[rid] = {"id": rid, **info}
        return rid
