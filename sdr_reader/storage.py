"""Record sinks: JSON Lines, CSV and SQLite, chosen by the output file's suffix.

``open_sink(path)`` returns a sink with ``write(record)``, ``close()`` and ``abort()``:

* ``.jsonl`` / ``.json`` / ``.ndjson``: one JSON object per line (``Record.to_dict()``).
* ``.csv``: one file per record type. The first type written goes to ``PATH``; any other type
  goes beside it as ``PATH`` with ``.<type>.csv`` (e.g. ``reads.gen2_command.csv``). Columns are
  the record's fields; nested values (``fields``) are JSON text.
* ``.db`` / ``.sqlite`` / ``.sqlite3``: SQLite, the embedded default store. One table per record
  type (columns added as new fields appear), a ``runs`` table, and ``run_id`` on every row so
  several runs share one store. WAL journal, commits in batches (``batch_records`` records or
  ``batch_seconds`` seconds, whichever comes first): a SIGKILL loses at most the batch not yet
  committed and the file always reopens cleanly.

Text sinks write to ``PATH.partial`` and rename it on ``close()``, so a failed run leaves no
partial output: ``abort()`` deletes it (and, for SQLite, deletes the run's rows, and the file
if this run created it). ``close()`` after Ctrl-C keeps everything written.
"""

import csv
import json
import os
import sqlite3
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

from .errors import InputError

TEXT_SUFFIXES = {".jsonl": "jsonl", ".json": "jsonl", ".ndjson": "jsonl", ".csv": "csv"}
DB_SUFFIXES = {".db", ".sqlite", ".sqlite3"}


def _as_dict(record) -> Dict[str, Any]:
    return record.to_dict() if hasattr(record, "to_dict") else dict(record)


class _AtomicText:
    """A text file written as ``PATH.partial`` and renamed into place on close."""

    def __init__(self, path: Path):
        self.path = path
        self.tmp = path.with_name(path.name + ".partial")
        try:
            self.fh = open(self.tmp, "w", newline="", encoding="utf-8")
        except OSError as e:
            raise InputError(f"{path}: cannot write output ({e.strerror})") from None

    def commit(self):
        self.fh.close()
        os.replace(self.tmp, self.path)

    def discard(self):
        self.fh.close()
        try:
            os.unlink(self.tmp)
        except FileNotFoundError:
            pass


class JsonlSink:
    """JSON Lines: one record per line, flushed every ``flush_every`` records."""

    def __init__(self, path, flush_every: int = 256):
        self.path = Path(path)
        self._f = _AtomicText(self.path)
        self._n = 0
        self._flush_every = flush_every
        self.count = 0

    def write(self, record) -> None:
        self._f.fh.write(json.dumps(_as_dict(record), separators=(",", ":")) + "\n")
        self.count += 1
        if self.count % self._flush_every == 0:
            self._f.fh.flush()

    def close(self) -> None:
        self._f.commit()

    def abort(self) -> None:
        self._f.discard()


class CsvSink:
    """CSV, one file per record type (see module docstring)."""

    def __init__(self, path):
        self.path = Path(path)
        self._files: Dict[str, _AtomicText] = {}
        self._writers: Dict[str, Any] = {}
        self._columns: Dict[str, List[str]] = {}
        self.count = 0

    def _path_for(self, rtype: str) -> Path:
        if not self._files:
            return self.path
        stem = self.path.name[: -len(self.path.suffix)] if self.path.suffix else self.path.name
        return self.path.with_name(f"{stem}.{rtype}.csv")

    def write(self, record) -> None:
        d = _as_dict(record)
        rtype = str(d.get("type", "record"))
        if rtype not in self._files:
            f = _AtomicText(self._path_for(rtype))
            self._files[rtype] = f
            self._columns[rtype] = list(d.keys())
            w = csv.writer(f.fh)
            w.writerow(self._columns[rtype])
            self._writers[rtype] = w
        row = []
        for c in self._columns[rtype]:
            v = d.get(c)
            if isinstance(v, (dict, list)):
                v = json.dumps(v, separators=(",", ":"))
            row.append("" if v is None else v)
        self._writers[rtype].writerow(row)
        self.count += 1

    def close(self) -> None:
        for f in self._files.values():
            f.commit()

    def abort(self) -> None:
        for f in self._files.values():
            f.discard()


def _sql_type(v: Any) -> str:
    if isinstance(v, bool) or isinstance(v, int):
        return "INTEGER"
    if isinstance(v, float):
        return "REAL"
    return "TEXT"


def _sql_value(v: Any) -> Any:
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))
    if isinstance(v, bool):
        return int(v)
    return v


def _ident(name: str) -> str:
    return '"' + str(name).replace('"', '""') + '"'


class SqliteSink:
    """SQLite store with WAL and batched commits (see module docstring)."""

    def __init__(self, path, batch_records: int = 500, batch_seconds: float = 1.0,
                 run_info: Optional[Dict[str, Any]] = None):
        self.path = Path(path)
        self._created = not self.path.exists()
        try:
            self.db = sqlite3.connect(str(self.path), isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.execute(
                "CREATE TABLE IF NOT EXISTS runs (run_id INTEGER PRIMARY KEY AUTOINCREMENT,"
                " started_utc REAL, finished_utc REAL, status TEXT, info TEXT)")
        except sqlite3.DatabaseError as e:
            raise InputError(f"{self.path}: not a usable SQLite database ({e})") from None
        cur = self.db.execute("INSERT INTO runs (started_utc, status, info) VALUES (?, 'running', ?)",
                              (time.time(), json.dumps(run_info or {})))
        self.run_id = cur.lastrowid
        self._columns: Dict[str, List[str]] = {}
        self._batch_records = batch_records
        self._batch_seconds = batch_seconds
        self._pending = 0
        self._batch_start = time.monotonic()
        self.count = 0
        self.committed = 0

    def _table_columns(self, table: str) -> List[str]:
        rows = self.db.execute(f"PRAGMA table_info({_ident(table)})").fetchall()
        return [r[1] for r in rows]

    def _ensure_table(self, table: str, d: Dict[str, Any]) -> None:
        cols = self._columns.get(table)
        if cols is None:
            cols = self._table_columns(table)
            if not cols:
                defs = ", ".join(f"{_ident(k)} {_sql_type(v)}" for k, v in d.items() if k != "run_id")
                self.db.execute(f"CREATE TABLE {_ident(table)} (run_id INTEGER, {defs})")
                self.db.execute(f"CREATE INDEX IF NOT EXISTS {_ident('idx_' + table + '_run')}"
                                f" ON {_ident(table)} (run_id, sample)")
                cols = self._table_columns(table)
            self._columns[table] = cols
        for k, v in d.items():
            if k not in cols:
                self.db.execute(f"ALTER TABLE {_ident(table)} ADD COLUMN {_ident(k)} {_sql_type(v)}")
                cols.append(k)

    def write(self, record) -> None:
        d = _as_dict(record)
        table = str(d.get("type", "record"))
        if self._pending == 0:
            self.db.execute("BEGIN")
            self._batch_start = time.monotonic()
        self._ensure_table(table, d)
        keys = ["run_id"] + list(d.keys())
        vals = [self.run_id] + [_sql_value(d[k]) for k in d]
        self.db.execute(f"INSERT INTO {_ident(table)} ({', '.join(map(_ident, keys))})"
                        f" VALUES ({', '.join('?' * len(keys))})", vals)
        self._pending += 1
        self.count += 1
        if self._pending >= self._batch_records or time.monotonic() - self._batch_start >= self._batch_seconds:
            self.flush()

    def flush(self) -> None:
        """Commit the current batch."""
        if self._pending:
            self.db.execute("COMMIT")
            self.committed += self._pending
            self._pending = 0

    def close(self, status: str = "ok") -> None:
        self.flush()
        self.db.execute("UPDATE runs SET finished_utc = ?, status = ? WHERE run_id = ?",
                        (time.time(), status, self.run_id))
        self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        self.db.close()

    def abort(self) -> None:
        """Remove this run's rows (and the file when this run created it)."""
        if self._pending:
            self.db.execute("ROLLBACK")
            self._pending = 0
        if self._created:
            self.db.close()
            for suffix in ("", "-wal", "-shm"):
                try:
                    os.unlink(str(self.path) + suffix)
                except FileNotFoundError:
                    pass
            return
        self.db.execute("BEGIN")
        for (table,) in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall():
            if table != "runs" and "run_id" in self._table_columns(table):
                self.db.execute(f"DELETE FROM {_ident(table)} WHERE run_id = ?", (self.run_id,))
        self.db.execute("DELETE FROM runs WHERE run_id = ?", (self.run_id,))
        self.db.execute("COMMIT")
        self.db.close()


def open_sink(path, **kwargs):
    """Open the sink for ``path`` by its suffix; InputError for an unknown suffix."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in DB_SUFFIXES:
        return SqliteSink(p, **kwargs)
    kind = TEXT_SUFFIXES.get(suffix)
    if kind == "jsonl":
        return JsonlSink(p)
    if kind == "csv":
        return CsvSink(p)
    raise InputError(f"{p}: unknown output format {suffix or '(no suffix)'!r};"
                     " use .jsonl, .csv or .db")


def read_records(path) -> List[Dict[str, Any]]:
    """Read every record back from a .jsonl, .csv (main file) or .db store, as dicts.

    For SQLite, rows of every record table are returned with their ``type``, ordered by
    (run_id, sample). Intended for tests, the summary tools and the localization importer.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if suffix in DB_SUFFIXES:
        db = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            out = []
            tables = [t for (t,) in db.execute("SELECT name FROM sqlite_master WHERE type='table'")]
            for t in tables:
                if t in ("runs", "sqlite_sequence"):
                    continue
                cur = db.execute(f"SELECT * FROM {_ident(t)} ORDER BY run_id, sample")
                names = [c[0] for c in cur.description]
                out.extend(dict(zip(names, row)) for row in cur.fetchall())
            return out
        finally:
            db.close()
    if suffix == ".csv":
        with open(p, newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))
    out = []
    with open(p, encoding="utf-8") as fh:
        for i, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise InputError(f"{p}:{i}: not valid JSON ({e.msg})") from None
    return out
