"""Sinks: same values in JSONL, CSV and SQLite; atomic text output; SIGINT and SIGKILL safety."""

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sdr_reader.errors import InputError
from sdr_reader.gen2.records import Gen2Command, Gen2Read
from sdr_reader.records import StreamHealth
from sdr_reader.storage import open_sink, read_records

ROOT = Path(__file__).resolve().parents[1]


def _reads():
    return [Gen2Read(sample=100 * i, time_s=i * 5e-5, utc=1.7e9 + i, kind="epc", epc=f"E200{i:04X}",
                     crc_ok=True, phase_rad=0.5 + i, rssi_dbfs=-40.0 - i, snr_db=float("nan"))
            for i in range(5)]


@pytest.mark.parametrize("suffix", [".jsonl", ".csv", ".db"])
def test_round_trip_values(tmp_path, suffix):
    path = tmp_path / f"reads{suffix}"
    sink = open_sink(path)
    for r in _reads():
        sink.write(r)
    sink.write(Gen2Command(sample=7, time_s=1e-6, name="Query", fields=(("Q", 4), ("DR", 8))))
    sink.close()
    rows = [r for r in read_records(path) if r["type"] == "gen2"]
    assert [r["epc"] for r in rows] == [f"E200{i:04X}" for i in range(5)]
    assert [float(r["phase_rad"]) for r in rows] == [0.5 + i for i in range(5)]
    assert all(r["snr_db"] in (None, "") for r in rows)  # NaN is written as null, never "nan"
    assert rows[2]["utc"] == "2023-11-14T22:13:22.000000Z"
    if suffix == ".csv":
        cmd = list(csv.DictReader(open(tmp_path / "reads.gen2_command.csv")))
        assert json.loads(cmd[0]["fields"]) == {"Q": 4, "DR": 8}
    else:
        cmd = [r for r in read_records(path) if r["type"] == "gen2_command"]
        fields = cmd[0]["fields"]
        assert (json.loads(fields) if isinstance(fields, str) else fields) == {"Q": 4, "DR": 8}
    assert not list(tmp_path.glob("*.partial"))


def test_abort_leaves_no_text_output(tmp_path):
    sink = open_sink(tmp_path / "r.jsonl")
    sink.write(_reads()[0])
    sink.abort()
    assert list(tmp_path.iterdir()) == []


def test_abort_removes_only_this_runs_rows(tmp_path):
    db = tmp_path / "store.db"
    s1 = open_sink(db)
    s1.write(_reads()[0])
    s1.close()
    s2 = open_sink(db, batch_records=1)
    for r in _reads():
        s2.write(r)
    s2.abort()
    assert len(read_records(db)) == 1
    s3 = open_sink(tmp_path / "new.db")
    s3.write(_reads()[0])
    s3.abort()
    assert not (tmp_path / "new.db").exists()


def test_unknown_suffix_and_corrupt_db(tmp_path):
    with pytest.raises(InputError, match="unknown output format"):
        open_sink(tmp_path / "x.txt")
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match="not a usable SQLite"):
        open_sink(bad)


WRITER = r"""
import sys, time
sys.path.insert(0, {root!r})
from sdr_reader.storage import open_sink
from sdr_reader.records import StreamHealth
sink = open_sink({path!r}, batch_records=100, batch_seconds=3600)
stop = []
import signal
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
i = 0
while not stop:
    sink.write(StreamHealth(sample=i, time_s=i * 1e-3, event="tick", detail="x" * 50))
    i += 1
    if i % 100 == 0:
        print(sink.committed, flush=True)
        time.sleep(0.002)
sink.close()
print("closed", i, flush=True)
"""


def _spawn(tmp_path, path):
    return subprocess.Popen([sys.executable, "-c", WRITER.format(root=str(ROOT), path=str(path))],
                            stdout=subprocess.PIPE, text=True)


def _wait_commits(proc, n):
    committed = 0
    while committed < n:
        line = proc.stdout.readline()
        assert line, "writer died"
        committed = int(line)
    return committed


def test_sigkill_loses_at_most_one_batch(tmp_path):
    db = tmp_path / "kill.db"
    proc = _spawn(tmp_path, db)
    committed = _wait_commits(proc, 1000)
    proc.kill()
    proc.wait()
    con = sqlite3.connect(str(db))
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n = con.execute("SELECT count(*) FROM health").fetchone()[0]
    samples = [r[0] for r in con.execute("SELECT sample FROM health ORDER BY sample")]
    con.close()
    assert committed <= n <= committed + 100  # the last printed count, plus at most one batch
    assert samples == list(range(n))  # whole batches, no holes
    s = open_sink(db)  # the store reopens and accepts the next run
    s.write(StreamHealth(sample=0, time_s=0.0))
    s.close()


def test_sigint_finishes_the_batch(tmp_path):
    db = tmp_path / "int.db"
    proc = _spawn(tmp_path, db)
    _wait_commits(proc, 500)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    total = int(out.strip().splitlines()[-1].split()[1])
    con = sqlite3.connect(str(db))
    assert con.execute("SELECT count(*) FROM health").fetchone()[0] == total
    assert con.execute("SELECT status FROM runs").fetchone()[0] == "ok"
    con.close()


def test_make_record_equals_the_dataclass_constructor_and_checks_names():
    from dataclasses import dataclass, fields

    import pytest

    from sdr_reader.records import Record, make_record
    from sdr_reader.sensors.records import SensorRead

    values = {f.name: None for f in fields(SensorRead)}
    values.update(sample=5, time_s=0.5, protocol="fsk", profile="p", fields=(("sensor", 3),), collided=False)
    fast, slow = make_record(SensorRead, values), SensorRead(**values)
    assert fast == slow and hash(fast) == hash(slow) and fast.to_dict() == slow.to_dict()
    with pytest.raises(Exception):
        fast.sample = 6                                   # still frozen
    with pytest.raises(TypeError, match="needs exactly the fields"):
        make_record(SensorRead, {"sample": 1, "time_s": 0.0})

    @dataclass(frozen=True)
    class Checked(Record):
        n: int = 0

        def __post_init__(self):
            if self.n < 0:
                raise ValueError("n < 0")

    with pytest.raises(ValueError):                       # __post_init__ is not skipped
        make_record(Checked, {"sample": 0, "time_s": 0.0, "utc": None, "n": -1})
