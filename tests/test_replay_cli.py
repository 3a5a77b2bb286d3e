"""`scanlines replay` as a user runs it (subprocess), on files it must refuse, files with
records it must skip and count, and cut files; `scanlines record` against an emulator in
a 16 m measuring mode. Zenoh on a free loopback port, Rerun off or saved to a file."""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
import re
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh

from service.recordings import MAGIC, RECORD, RawRecording, read_raw
from service.zenoh_config import session_config
from tests._helpers import cli, free_port
from tests.test_run_e2e import FAST, record_emulator

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


def replay(file, *options: str, timeout: float = 90) -> subprocess.CompletedProcess:
    """`scanlines replay FILE OPTIONS` (FILE first: --rerun takes several values)."""
    return cli("replay", str(file), *options, timeout=timeout)


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in proc.stderr.splitlines() if "error:" in ln]


def summary_scans(stdout: str) -> int:
    return int(re.search(r"scanlines replay: (\d+) scans, ", stdout).group(1))


def carmen_line(ranges: list[str], t: str) -> str:
    return f"FLASER {len(ranges)} {' '.join(ranges)} 0 0 0 0 0 0 {t} host {t}\n"


# ------------------------------------------------------------ refused outright

BAD_FILES = {  # name: (content, what stderr says)
    "passwd": (b"root:x:0:0:root:/root:/bin/bash\n", "is none of the formats replay reads"),
    "empty": (b"", "the file is empty"),
    "elf": (open(sys.executable, "rb").read(100_000), "is none of the formats replay reads"),  # noqa: SIM115
    "bad-json.raw": (MAGIC + b"{oops\n", "header is not valid JSON"),
    "no-newline.raw": (MAGIC + b'{"baud": 38400' + b" " * 100_000, "header line has no end"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_a_file_replay_cannot_read_is_a_one_line_error(tmp_path, name):
    content, message = BAD_FILES[name]
    path = tmp_path / name
    path.write_bytes(content)
    proc = replay(path, "--speed", "max", "--listen", f"tcp/127.0.0.1:{free_port()}",
                  "--rerun=off", timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and message in proc.stderr and str(path) in proc.stderr
    if "raw" not in name:
        assert "accepted: a scanlines-raw recording" in proc.stderr


def test_a_bad_measuring_mode_is_a_one_line_error(shared_data):
    proc = replay(shared_data / "lms200-real-38400.bin", "--measuring-mode", "16m", timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert "--measuring-mode: invalid value '16m'; accepted: 0x00, 0x01" in proc.stderr


# ------------------------------------------------- skipped, counted, delivered

def test_skipped_lines_are_counted_and_subscribers_get_what_the_summary_reports(tmp_path, shared_data):
    with gzip.open(shared_data / "laserazos-sm3.clf.gz", "rt") as fh:
        good = [ln.split() for ln in fh if ln.startswith("FLASER")][:25]
    lines = []
    for i, f in enumerate(good):  # re-timed 20 ms apart, so --speed 1 takes half a second
        n = int(f[1])
        lines.append(carmen_line(f[2:2 + n], f"{1000 + 0.02 * i:.3f}"))
    r = good[0][2:2 + 361]
    bad = [carmen_line(["nan"] + r[1:], "1000.1"), carmen_line(r[:-1] + ["inf"], "1000.1"),
           carmen_line(["-1"] + r[1:], "1000.1"), carmen_line(r, "nan"), carmen_line(r, "inf"),
           carmen_line(r, "1e18"), carmen_line(r[:100], "1000.1").replace("FLASER 100", "FLASER 361"),
           carmen_line(["x"] + r[1:], "1000.1")]
    log = tmp_path / "mixed.clf"
    log.write_text("".join(lines[:10] + bad + lines[10:]))

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rrd = tmp_path / "out.rrd"
    got: list[dict] = []
    lock = threading.Lock()

    def on_lines(sample):
        with lock:
            got.append(json.loads(sample.payload.to_bytes()))

    with zenoh.open(session_config(listen=[endpoint])) as session:
        sub = session.declare_subscriber("scanlines/lms0/lines", on_lines)
        proc = replay(log, "--speed", "1", "--listen", f"tcp/127.0.0.1:{free_port()}",
                      "--connect", endpoint, "--rerun", f"save:{rrd}")
        sub.undeclare()
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and error_lines(proc) == []
    assert summary_scans(proc.stdout) == 25
    assert ("skipped 8 malformed FLASER lines (NaN or infinite 4, bad timestamp 1, negative range 1, "
            "non-numeric 1, wrong field count 1)") in proc.stdout
    # The subscriber may miss the first messages while the link comes up (DROP publishers),
    # never one after: what it got is the tail of the 25, in order, all with finite stamps.
    seqs = [m["sequence"] for m in got]
    assert seqs and seqs == list(range(25 - len(seqs), 25))
    assert all(math.isfinite(m["stamp"]) for m in got)
    from rerun.chunk import RrdReader

    rows = sum(c.num_rows for c in RrdReader(str(rrd)).stream() if c.entity_path == "/map/laser/points")
    assert rows == 25  # the recording got exactly what the summary reports


def cut_gz(tmp_path, shared_data):
    path = tmp_path / "cut.clf.gz"
    path.write_bytes((shared_data / "laserazos-sm3.clf.gz").read_bytes()[:150_000])
    return path


def corrupt_raw(tmp_path, shared_data):
    stream = (shared_data / "lms200-real-38400.bin").read_bytes()
    path = tmp_path / "corrupt.raw"
    with open(path, "wb") as fh:
        fh.write(MAGIC + b'{"baud": 38400, "measuring_mode": 4}\n')
        t = 1000.0
        bad_times = {8192: math.nan, 16384: math.inf, 24576: 1e18}  # re-timed, counted
        for i in range(0, len(stream) // 2, 4096):
            fh.write(RECORD.pack(bad_times.get(i, t), len(stream[i:i + 4096])) + stream[i:i + 4096])
            t += 1.07  # 4096 bytes at 38400 Bd
        fh.write(RECORD.pack(t, 10**9) + stream[:4096])  # a length no record has
    return path


@pytest.mark.parametrize("make, speed, problem", [
    (cut_gz, "max", "EOFError: Compressed file ended"),
    (corrupt_raw, "20", "corrupt record length 1000000000"),  # timed: bad times must not hang it
])
def test_a_cut_or_corrupt_file_says_how_many_scans_it_read_and_exits_1(tmp_path, shared_data, make,
                                                                     speed, problem):
    path = make(tmp_path, shared_data)
    proc = replay(path, "--speed", speed, "--listen", f"tcp/127.0.0.1:{free_port()}", "--rerun=off")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    scans = summary_scans(proc.stdout)
    assert scans > 10
    (err,) = error_lines(proc)
    assert problem in err and f"replayed the {scans} scans before" in err
    assert proc.stderr.count(problem.split(":")[0]) == 1  # said once, not logged twice
    if path.suffix == ".raw":
        assert "3 records with a time that is no time" in proc.stdout


# ------------------------------------------------- item 3: a 16 m-mode round trip

def test_record_then_replay_keeps_16m_mode_ranges_beyond_8_19_m(tmp_path):
    raw = tmp_path / "m16.raw"
    _, history = record_emulator(dataclasses.replace(FAST, measuring_mode=4), raw)
    header, _ = read_raw(raw)
    assert header["measuring_mode"] == 4 and header["units"] == "mm" and header["model"]
    scans = list(RawRecording(str(raw)))
    assert len(scans) >= 20
    def key(ranges):  # a scan's readings in mm, no return as -1
        return np.where(np.isnan(ranges), -1, np.rint(np.asarray(ranges) * 1000)).astype(np.int32).tobytes()

    sent = {key(h.ranges) for h in history}
    same = [scan for scan in scans if key(scan.ranges) in sent]
    assert len(same) >= 0.95 * len(scans)  # as in test_run_e2e: a scan may be cut at the start
    beyond = sum(int((scan.ranges > 8.192).sum()) for scan in same)
    assert beyond > 100  # bit 13 kept: 14-bit distances up to 16.37 m
