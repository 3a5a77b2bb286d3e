"""End to end: emulator (pty) -> `scanlines run` (subprocess) -> Zenoh subscriber (this process).

Loopback only, a free port per test, multicast and gossip scouting off.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from fixtures.emulator import DeviceSettings, Emulator
from fixtures.world import paper_world
from service.zenoh_config import client_config
from tests._helpers import FAST_DEVICE, Collector, cli, daemon, free_port, terminate, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(90)]

FAST = DeviceSettings(**FAST_DEVICE)


def wall_match_fraction(msgs: list[dict], emu: Emulator) -> tuple[float, int]:
    """Fraction of the received lines that are one of the world's walls at the pose the
    emulator had when it sent that scan (matched by the scan's timestamp, which the host
    never makes earlier than the telegram's end (tests/test_session.py): the last telegram
    that ended by then (1 ms for the two clocks), if less than the time between telegrams
    before it, so that a timestamp a loaded host made late by up to an interval still finds
    its own scan; the nearest telegram would be the next one once it is half an interval
    late)."""
    world = paper_world()
    history = list(emu.history)
    t_end = np.array([h.t_end for h in history])
    gap = float(np.median(np.diff(t_end)))
    matched = total = 0
    for m in msgs:
        k = int(np.searchsorted(t_end, m["stamp"] + 0.001, side="right")) - 1
        if k < 0 or m["stamp"] - t_end[k] > gap or history[k].pose is None:
            continue
        walls = [w.in_scan_frame(history[k].pose) for w in world.walls]
        for ln in m["lines"]:
            if ln["n_points"] < 15:
                continue
            total += 1
            for r_w, a_w in walls:
                da = (ln["alpha"] - a_w + np.pi) % (2 * np.pi) - np.pi
                if abs(ln["r"] - r_w) < 0.1 and abs(da) < 0.06:
                    matched += 1
                    break
    return (matched / total if total else 0.0), total


def record_emulator(settings: DeviceSettings, raw, duration: float = 1.5):
    """``scanlines record`` of an emulator with ``settings`` for ``duration`` s into ``raw``;
    returns the finished process and the telegrams the emulator sent intact. The record
    must leave the device at 9600 Bd."""
    with Emulator(settings) as emu:
        rec = cli("record", "--port", emu.path, "--out", str(raw), "--baud", "500000",
                  "--duration", str(duration))
        assert rec.returncode == 0, rec.stderr
        assert emu.wait_for(lambda e: e.baud == 9600, timeout=5.0)
        return rec, [h for h in emu.history if h.intact]

def test_run_publishes_world_lines_answers_queries_and_stops_cleanly(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rrd = tmp_path / "run.rrd"
    with Emulator(FAST) as emu, zenoh.open(client_config([endpoint])) as session:
        alive: list[str] = []
        session.liveliness().declare_subscriber(
            "scanlines/e2e/alive", lambda s: alive.append(str(s.kind).rsplit(".", 1)[-1]),
            history=True)
        lines = Collector(session, "scanlines/*/lines")
        with daemon("--port", emu.path, "--baud", "500000", "--sensor", "e2e", "--listen", endpoint,
                    "--rerun", f"save:{rrd}", "--status-interval", "1") as proc:
            assert wait_until(lambda: lines.count(sensor="e2e") >= 40, 30), "".join(proc.output)
            assert wait_until(lambda: "PUT" in alive, 5)
            # What a loaded machine does to the daemon: holds it up while the device streams.
            # Nothing below may depend on how many scans that costs.
            os.killpg(proc.pid, signal.SIGSTOP)
            time.sleep(0.5)  # the hold-up being reproduced, not synchronisation
            os.killpg(proc.pid, signal.SIGCONT)
            assert emu.baud == 500000

            # The queryable answers with the latest lines, scan, status and (tracking on by
            # default) pose and the map, on their own keys.
            assert wait_until(lambda: any("status" in line for line in proc.output), 5)
            replies = {}
            for _ in range(50):
                replies = {str(r.ok.key_expr): r.ok for r in session.get("scanlines/e2e/**", timeout=3)
                           if r.ok is not None}
                if len(replies) == 5:
                    break
                time.sleep(0.1)
            assert set(replies) == {"scanlines/e2e/lines", "scanlines/e2e/scan", "scanlines/e2e/status",
                                    "scanlines/e2e/pose", "scanlines/e2e/map"}
            status = json.loads(replies["scanlines/e2e/status"].payload.to_bytes())
            assert status["schema"] == "scanlines/status/v1" and status["streaming"] is True

            # What the pipeline counts, not how fast a loaded machine lets it go (the drop
            # budget is benchmarks/bench_latency.py's): every lines message comes from a
            # scan the status counts; a scan is processed, dropped or an extraction error.
            received, counted_at = lines.count(sensor="e2e"), time.time()

            def status_after() -> dict | None:  # the queryable holds the last status sent
                got = [json.loads(r.ok.payload.to_bytes()) for r in
                       session.get("scanlines/e2e/status", timeout=3) if r.ok is not None]
                return got[0] if got and got[0]["stamp"] > counted_at else None

            assert wait_until(lambda: status_after() is not None, 10, step=0.2)
            final = status_after()
            assert final["scans"] >= received > 0, (final, received)
            assert final["scans_per_s"] > 0 and final["crc_errors"] == 0, final
            assert final["dropped"] >= 0 and final["extract_errors"] == 0, final
            rerun_published = final["sinks"]["rerun"]["published"]
            assert rerun_published + final["sinks"]["rerun"]["dropped"] <= final["scans"], final

            # A subscriber that goes away and comes back receives again.
            with zenoh.open(client_config([endpoint])) as second:
                again = Collector(second, "scanlines/e2e/lines")
                assert wait_until(lambda: again.count() >= 5, 10)
            with zenoh.open(client_config([endpoint])) as third:
                back = Collector(third, "scanlines/e2e/lines")
                assert wait_until(lambda: back.count() >= 5, 10)

            assert terminate(proc) == 0, "".join(proc.output)
        assert emu.wait_for(lambda e: e.baud == 9600, timeout=5.0)
        assert wait_until(lambda: "DELETE" in alive, 5)
        lines.sub.undeclare()

    msgs = [m for m in lines.msgs if m["sensor"] == "e2e"]
    assert all(m["_encoding"] == "application/json" for m in msgs)
    seqs = [m["sequence"] for m in msgs]
    assert seqs == sorted(seqs)
    fraction, total = wall_match_fraction(msgs, emu)
    assert total >= 40 and fraction >= 0.9, (fraction, total)
    out = "".join(proc.output)
    assert "Traceback" not in out
    assert "status e2e:" in out and "scans/s" in out

    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(rrd)).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
            assert {"scan", "sensor_time"} <= set(chunk.timeline_names) or chunk.entity_path == "/log"
    # The file holds every scan the Rerun sink had published by that status, and later ones
    # (what its own queue drops under load is counted in the status, not lost silently).
    assert rows["/map/laser/points"] >= rerun_published > 0
    assert rows["/map/laser/lines"] == rows["/map/laser/points"]
    assert rows["/log"] >= 1


def test_unplug_and_power_cycle_mid_run_lines_resume():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Emulator(FAST) as emu, zenoh.open(client_config([endpoint])) as session:
        lines = Collector(session, "scanlines/lms0/lines")
        statuses = Collector(session, "scanlines/lms0/status")
        with daemon("--port", emu.path, "--baud", "500000", "--listen", endpoint, "--rerun", "off",
                    "--status-interval", "0.5") as proc:
            assert wait_until(lambda: lines.count() >= 10, 30), "".join(proc.output)
            before = lines.count()
            emu.unplug(0.5)
            assert wait_until(lambda: lines.count() >= before + 10, 20), "".join(proc.output)
            before = lines.count()
            emu.power_cycle()
            assert wait_until(lambda: lines.count() >= before + 10, 20), "".join(proc.output)
            assert wait_until(lambda: statuses.msgs and statuses.msgs[-1]["reconnects"] >= 2, 5), \
                statuses.msgs[-1:]
            assert terminate(proc) == 0, "".join(proc.output)
        assert emu.wait_for(lambda e: e.baud == 9600, timeout=5.0)
        lines.sub.undeclare()
        statuses.sub.undeclare()
    seqs = [m["sequence"] for m in lines.msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert "Traceback" not in "".join(proc.output)


def test_run_with_a_missing_port_is_one_line_exit_2(tmp_path):
    proc = cli("run", "--port", str(tmp_path / "ttyNOPE"), "--rerun", "off", "--listen",
               f"tcp/127.0.0.1:{free_port()}", timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert "ttyNOPE" in proc.stderr and "Traceback" not in proc.stderr


def test_run_with_a_taken_zenoh_port_is_one_line_exit_2():
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        proc = cli("run", "--rerun", "off", "--listen", f"tcp/127.0.0.1:{port}", timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert "zenoh" in proc.stderr.lower() and "Traceback" not in proc.stderr


def test_two_daemons_with_builtin_emulators_one_wildcard_subscriber_and_an_absent_viewer():
    """Two daemons on their built-in emulators, one subscriber on both endpoints gets every
    sensor; the front one streams to a Rerun viewer that is not there, which never blocks
    its pipeline (two independent checks sharing the daemons' start-up)."""
    e1, e2 = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    nobody = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with zenoh.open(client_config([e1, e2])) as session:
        lines = Collector(session, "scanlines/*/lines")
        statuses = Collector(session, "scanlines/front/status")
        with daemon("--sensor", "front", "--listen", e1, "--rerun", f"connect:{nobody}",
                    "--status-interval", "1") as front, \
                daemon("--sensor", "rear", "--listen", e2, "--rerun", "off") as rear:
            assert wait_until(lambda: lines.count(sensor="front") >= 10
                              and lines.count(sensor="rear") >= 5, 40), \
                "".join(front.output) + "".join(rear.output)
            assert "built-in LMS2xx emulator" in "".join(front.output)
            assert terminate(rear) == 0, "".join(rear.output)

            assert wait_until(lambda: len(statuses.msgs) >= 4, 10)
            # The pipeline goes on while the Rerun sink has nowhere to send to: scans are
            # processed and lines published status after status (its pace on an idle machine,
            # the device's 37.5 Hz, is benchmarks/bench_latency.py's to measure).
            before = lines.count(sensor="front")
            assert wait_until(lambda: lines.count(sensor="front") >= before + 20, 20), statuses.msgs[-1:]
            n = len(statuses.msgs)
            assert wait_until(lambda: len(statuses.msgs) >= n + 2, 10)
            first, last = statuses.msgs[1], statuses.msgs[-1]
            assert last["scans"] > first["scans"] and last["streaming"], statuses.msgs
            assert last["sinks"]["zenoh"]["state"] == "open", last
            t0 = time.monotonic()
            assert terminate(front, 20) == 0, "".join(front.output)
            assert time.monotonic() - t0 < 10
        lines.sub.undeclare()
        statuses.sub.undeclare()
    assert "Traceback" not in "".join(front.output) + "".join(rear.output)


def test_record_then_replay_gives_back_the_emulators_scans(tmp_path):
    from service import payloads

    raw = tmp_path / "rec.raw"
    rec, history = record_emulator(FAST, raw)
    recorded = int(rec.stderr.rsplit("scanlines record: ", 1)[1].split()[0])
    assert recorded >= 30  # 1.5 s at 37.5 Hz, minus set-up

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rrd = tmp_path / "replay.rrd"
    got: list[bytes] = []
    from service.zenoh_config import session_config

    # This time the subscriber listens and the replay connects to it (at once, on start-up).
    with zenoh.open(session_config(listen=[endpoint])) as session:
        sub = session.declare_subscriber("scanlines/lms0/scan", lambda s: got.append(s.payload.to_bytes()))
        rep = subprocess.Popen([sys.executable, "-m", "service.cli", "replay", str(raw), "--speed", "1",
                                "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint,
                                "--rerun", f"save:{rrd}"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out, _ = rep.communicate(timeout=60)
        assert rep.returncode == 0, out
        sub.undeclare()
    assert f"scanlines replay: {recorded} scans" in out
    # What came over Zenoh is bit for bit what the emulator sent (mm resolution, NaN alike).
    # Matched by content (the simulated noise makes every scan different): the time only
    # narrows the search, since the recorded stamps are when a loaded host read the bytes.
    t_end = np.array([h.t_end for h in history])
    exact = 0
    for body in got:
        scan = payloads.decode_scan(body)
        near = np.flatnonzero(np.abs(t_end - scan.timestamp) <= 1.0)
        if any(np.array_equal(np.float32(history[k].ranges), scan.ranges, equal_nan=True) for k in near):
            exact += 1
    assert len(got) >= recorded // 2  # the first ones may go out while the link comes up
    assert exact >= 0.95 * len(got)

    from rerun.chunk import RrdReader

    rows = sum(c.num_rows for c in RrdReader(str(rrd)).stream() if c.entity_path == "/map/laser/points")
    assert rows == recorded  # --speed 1 still delivers every scan to the file


def test_replay_real_recordings(shared_data):
    port = f"tcp/127.0.0.1:{free_port()}"
    bare = cli("replay", str(shared_data / "lms200-real-38400.bin"), "--speed", "max",
               "--rerun", "off", "--listen", port)
    assert bare.returncode == 0, bare.stderr
    assert "scanlines replay: 227 scans" in bare.stdout  # every scan of the real LMS200 stream
    assert "crc errors 0" in bare.stdout
    carmen = cli("replay", str(shared_data / "laserazos-sm3.clf.gz"), "--speed", "max", "--limit", "60",
                 "--rerun", "off", "--listen", port)
    assert carmen.returncode == 0, carmen.stderr
    assert "scanlines replay: 60 scans" in carmen.stdout and "dropped 0" in carmen.stdout
