"""The results store: one Parquet file per case under ``<out>/cases/``, keyed by case id.

A case's summary row (in the file's metadata) and its per-frame table (with each muscle's
stress and activation) are written together to a temporary name and renamed into place, so
a case is stored whole or not at all.  The harness's main process is the only writer.
``summary.csv`` and ``frames.csv`` are derived from the store (:meth:`Store.export`)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

ROW_KEY = b"bench_row"
#: The run kept for rescoring (``bench.harness.runs``), beside the row.
RUN_KEY = b"bench_run"
#: A digest of everything a table is built from that the pages' checksums do not cover: the summary row,
#: the kept run, and the columns' names and types and the number of rows (all in the file's footer).
DIGEST_KEY = b"bench_digest"
#: What reading a damaged case file can raise.
DAMAGE = (OSError, ValueError, pa.ArrowException)
#: A case file's name (``bench.harness.cases.Case.slug``: ``problem__solver__backend__mode__<sha1 of the id>``) or
#: a temporary of one.
CASE_FILE = re.compile(r"\.?[^/]+__[0-9a-f]{12}\.parquet(\.tmp-\d+)?")
#: Statuses that ``--resume`` runs again (a crash may have been fixed since).
RERUN_ON_RESUME = ("error",)


def _jsonable(value):
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return None if math.isnan(v) else v
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


#: What :meth:`Store.check` found, by (path, size, modification time).
_CHECKED: dict[tuple, str | None] = {}


class Store:
    def __init__(self, out: Path):
        self.out = Path(out)
        self.dir = self.out / "cases"
        self._warned: set[Path] = set()

    def path(self, case) -> Path:
        return self.dir / f"{case.slug}.parquet"

    def clear(self) -> list[Path]:
        """Delete the case files this suite wrote (named ``<slug>.parquet``, or a temporary of
        one); any other file under ``cases/`` is the user's and stays."""
        gone = []
        for p in sorted(self.dir.iterdir()) if self.dir.is_dir() else []:
            if p.is_file() and CASE_FILE.fullmatch(p.name):
                p.unlink()
                gone.append(p)
        if self.dir.is_dir() and not any(self.dir.iterdir()):
            self.dir.rmdir()
        return gone

    def remove_temporaries(self) -> list[Path]:
        """Delete files an interrupted write left under their temporary names (the caller
        holds the output folder's lock, so no other writer is using them)."""
        gone = []
        for folder in (self.out, self.dir):
            for p in folder.glob(".*.tmp-*") if folder.exists() else []:
                p.unlink(missing_ok=True)
                gone.append(p)
        return gone

    def write(self, case, row: dict, frames: pd.DataFrame | None, run_meta: bytes | None = None) -> Path:
        """Store one case atomically (temporary file, then rename): its row, its per-frame
        table and its kept run's metadata (``bench.harness.runs``)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        frames = frames if frames is not None else pd.DataFrame()
        # Activations (sigma / ub, for display) to 7 significant digits; stresses and every
        # metric stay float64 (the certificate's inputs)
        per_muscle = [c for c in frames.columns if c.startswith("activation_") and c != "activation_max"]
        if per_muscle:
            frames = frames.astype({c: "float32" for c in per_muscle})
        table = pa.Table.from_pandas(frames, preserve_index=False)
        # No pandas metadata in the footer (with ~150 columns it was a quarter of a small case's
        # file, twice: Arrow's schema holds a copy); the columns' own types read back as written.
        meta = {k: v for k, v in (table.schema.metadata or {}).items() if k != b"pandas"}
        meta[ROW_KEY] = json.dumps({k: _jsonable(v) for k, v in row.items()}, default=str).encode()
        if run_meta is not None:
            meta[RUN_KEY] = run_meta
        meta[DIGEST_KEY] = footer_digest(meta, table.schema, table.num_rows).encode()
        table = table.replace_schema_metadata(meta)
        final = self.path(case)
        tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
        floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
        # Compact: floats byte-split then zstd (lossless; -23 % against snappy on a full run)
        pq.write_table(table, tmp, compression="zstd", compression_level=3, use_byte_stream_split=floats,
                       use_dictionary=[c for c in table.column_names if c not in floats], write_statistics=False,
                       write_page_checksum=True)  # a damaged page is found on reading, not decoded
        os.replace(tmp, final)
        return final

    @staticmethod
    def read_row(path: Path) -> dict:
        meta = file_metadata(path)
        if ROW_KEY not in meta:
            raise ValueError(f"{path}: not a case file of this suite (no summary row in its metadata)")
        return json.loads(meta[ROW_KEY])

    @staticmethod
    def read_table(path: Path, columns: list[str] | None = None) -> pa.Table:
        """A case file's per-frame table, every page checked against its checksum (a damaged
        file raises one of :data:`DAMAGE`)."""
        return pq.read_table(path, columns=columns, page_checksum_verification=True)

    def check(self, path: Path) -> str | None:
        """What is wrong with a case file (None: nothing): unreadable metadata or data, or a
        summary row for another case than the one its name stands for.  Each file is checked
        once per content (size and modification time) in this process."""
        path = Path(path)
        try:
            st = path.stat()
        except OSError as exc:
            return f"cannot be read ({exc.strerror or exc})"
        key = (str(path), st.st_size, st.st_mtime_ns)
        if key not in _CHECKED:
            _CHECKED[key] = self._problem(path)
        return _CHECKED[key]

    def _problem(self, path: Path) -> str | None:
        try:
            meta = file_metadata(path)
            row = self.read_row(path)
            table = self.read_table(path)
        except DAMAGE as exc:
            return f"is damaged ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        stored = meta.get(DIGEST_KEY)  # a file of an earlier version has none: its pages' checksums alone
        if stored is not None and stored.decode(errors="replace") != footer_digest(meta, table.schema, table.num_rows):
            return "is damaged (its summary row, kept run or columns do not match their digest)"
        case_id = row.get("case_id")
        if not isinstance(case_id, str) or not path.name.endswith(f"__{slug_digest(case_id)}.parquet"):
            return f"holds case '{case_id}', not the case its file name stands for (copied or renamed?)"
        return None

    def files(self) -> list[Path]:
        """The sound case files; a damaged or misplaced one is named in a warning and left out
        (``--resume`` runs its case again and replaces it)."""
        good = []
        for p in sorted(self.dir.glob("*.parquet")) if self.dir.exists() else []:
            problem = self.check(p)
            if problem is not None:
                if p not in self._warned:
                    warn(f"{p} {problem}; left out, and `--resume` runs its case again")
                    self._warned.add(p)
                continue
            good.append(p)
        return good

    def check_runs_format(self) -> None:
        """Refuse (UsageError, one line) a store whose kept runs another layout wrote."""
        from bench.harness.runs import check_format

        for p in self.files():
            check_format(file_metadata(p).get(RUN_KEY), str(self.dir.parent))

    def rows(self) -> list[dict]:
        return [self.read_row(p) for p in self.files()]

    def done(self, case, fingerprint: str) -> bool:
        """Whether the store holds this case, made with the same settings, not to be rerun."""
        path = self.path(case)
        if not path.exists() or self.check(path) is not None:
            return False
        row = self.read_row(path)
        return (row.get("case_id") == case.id and row.get("settings_fingerprint") == fingerprint
                and row.get("status") not in RERUN_ON_RESUME)

    def frames(self, columns: list[str] | None = None) -> pd.DataFrame:
        """Every stored case's per-frame table, concatenated (optionally only some columns)."""
        parts = []
        for p in self.files():
            table = self.read_table(p)
            if table.num_rows == 0:
                continue
            names = table.column_names if columns is None else [c for c in columns if c in table.column_names]
            parts.append(table.select(names).to_pandas())
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()

    def case_frames(self, case_id: str) -> pd.DataFrame:
        """One case's per-frame table, read from its own file (named by its id's slug)."""
        for path in self.dir.glob(f"*__{slug_digest(case_id)}.parquet") if self.dir.is_dir() else []:
            if self.check(path) is None and self.read_row(path).get("case_id") == case_id:
                return self.read_table(path).to_pandas()
        for p in self.files():  # a value printed differently in the id than when stored
            if self.read_row(p).get("case_id") == case_id:
                return self.read_table(p).to_pandas()
        raise KeyError(f"no case '{case_id}' in {self.dir}")

    def export(self, columns: list[str], order: list[str] | None = None, csv: bool | None = None) -> pd.DataFrame:
        """Write ``summary.csv`` from the store (rows in ``order`` (case ids) first, then the
        rest) and, with ``csv``, ``frames.csv`` (every case's per-frame table without the
        per-muscle columns, which stay in the store); ``csv=False`` removes a ``frames.csv``
        left from an earlier export, so that no table disagrees with the store; ``None``
        rewrites one that is there."""
        if csv is None:
            csv = (self.out / "frames.csv").exists()
        files = self.files()
        rows = [self.read_row(p) for p in files]
        rank = {cid: i for i, cid in enumerate(order or [])}
        rows.sort(key=lambda r: (rank.get(r.get("case_id"), len(rank)), str(r.get("case_id"))))
        summary = pd.DataFrame(rows)
        extra = [c for c in summary.columns if c not in columns]
        summary = summary.reindex(columns=list(columns) + extra)
        _atomic_csv(summary, self.out / "summary.csv")
        if not csv:
            (self.out / "frames.csv").unlink(missing_ok=True)
            return summary
        df = self.frames_table([r["case_id"] for r in rows])
        if df is not None:
            _atomic_csv(df, self.out / "frames.csv")
        return summary

    def frames_table(self, order: list[str] | None = None) -> pd.DataFrame | None:
        """Every case's per-frame table in one, cases in ``order`` (what ``frames.csv`` holds: the
        per-muscle columns stay in the case files); None when no case has frames."""
        df = self.frames()
        if df.empty:
            return None
        df = df.drop(columns=[c for c in df.columns if c.startswith(("stress_", "activation_", "run:"))
                              and c != "activation_max"])
        ids = order or list(dict.fromkeys(df["case_id"]))
        df["_rank"] = df["case_id"].map({cid: i for i, cid in enumerate(ids)})
        return df.sort_values(["_rank", "frame"], kind="stable").drop(columns="_rank").reset_index(drop=True)


def slug_digest(case_id: str) -> str:
    """The hash that ends a case file's name (``bench.harness.cases.Case.slug``)."""
    return hashlib.sha1(case_id.encode()).hexdigest()[:12]


def footer_digest(meta: dict, schema: pa.Schema, rows: int) -> str:
    """SHA-256 of a case file's row, kept run, column names and types and row count."""
    h = hashlib.sha256()
    for key in (ROW_KEY, RUN_KEY):
        value = meta.get(key, b"")
        h.update(len(value).to_bytes(8, "little") + value)
    columns = json.dumps([[f.name, str(f.type)] for f in schema] + [rows]).encode()
    h.update(columns)
    return h.hexdigest()


def file_metadata(path: Path) -> dict:
    """A case file's key-value metadata (its summary row, its run)."""
    return pq.read_metadata(path).metadata or {}


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def _atomic_csv(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    df.to_csv(tmp, index=False, float_format="%.9g")
    os.replace(tmp, path)


def stresses_long(frames: pd.DataFrame, muscles: list[str]) -> pd.DataFrame:
    """Long table (case, frame, muscle, stress, activation) from stored per-frame tables."""
    keys = ["case_id", "problem", "solver", "backend", "mode", "frame", "t_s"]
    parts = []
    for mu in muscles:
        col = f"stress_{mu}_Ncm2"
        if col not in frames:
            continue
        part = frames[keys].copy()
        part["muscle"] = mu
        part["stress_Ncm2"] = frames[col].to_numpy()
        part["activation"] = frames[f"activation_{mu}"].to_numpy()
        parts.append(part)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=keys + ["muscle", "stress_Ncm2"])
