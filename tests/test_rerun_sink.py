"""RerunSink: a saved recording read back with Rerun's own reader; serve binds loopback only."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from driver.scan import DeviceConfig, Reason, Scan
from fixtures.world import NoiseModel, paper_world, poses_along_path, simulate_scan
from mapping import extract_lines
from service.sinks import DeviceEvent, ScanStats
from service.sinks.rerun_sink import RerunSink, class_ids

pytestmark = pytest.mark.timeout(60)


def world_scans(n: int, seed: int = 0) -> list[Scan]:
    world, cfg = paper_world(), DeviceConfig()
    angles = cfg.variant.angles()
    rng = np.random.default_rng(seed)
    out = []
    for i, pose in enumerate(poses_along_path(world, n)):
        sim = simulate_scan(world, pose, angles, NoiseModel(), rng)
        reasons = np.where(np.isnan(sim.ranges), Reason.NO_MEASUREMENT, Reason.OK).astype(np.uint16)
        out.append(Scan(sim.ranges, angles, reasons, np.zeros(len(angles), np.uint8),
                        1765630000.0 + i / 37.5, i, None, None, None, cfg))
    return out


def read_chunks(path):
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    timelines: dict[str, set] = {}
    batches: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            rows.setdefault(chunk.entity_path + ":static", 0)
            rows[chunk.entity_path + ":static"] += chunk.num_rows
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
        batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return rows, timelines, batches


def column(batches, name):
    import pyarrow as pa

    values = []
    for b in batches:
        col = b.column(name)
        values.extend(pa.array(col).to_pylist())
    return values


def test_saved_recording_has_the_entities_timelines_and_values(tmp_path):
    path = tmp_path / "run.rrd"
    sink = RerunSink("save", path=str(path), sensor="front")
    scans = world_scans(12)
    sink.open()
    expected_ms, expected_lines, expected_classified = [], [], 0
    for i, sc in enumerate(scans):
        lines = extract_lines(sc.ranges, sc.angles, seed=i)
        proc = 0.001 * (i + 1)
        sink.publish(sc, lines, ScanStats(processing_s=proc, received=time.time(), n_lines=len(lines)))
        expected_ms.append(proc * 1e3)
        expected_lines.append(len(lines))
        if i == 0:
            expected_classified = int(np.count_nonzero(class_ids(len(sc.ranges), lines)))
    sink.event(DeviceEvent("reconnect", "port reopened", level="warn"))
    sink.event(DeviceEvent("error", "crc storm", level="error"))
    sink.close()

    rows, timelines, batches = read_chunks(path)
    for entity in ("/map/points", "/map/lines", "/stats/processing_ms", "/stats/lines_per_scan"):
        assert rows[entity] == 12, entity
        assert {"scan", "sensor_time"} <= timelines[entity]
    assert rows["/log"] == 2
    for static in ("/map:static", "/map/sensor:static", "/stats/processing_ms:static"):
        assert static in rows
    assert column(batches["/stats/processing_ms"], "Scalars:scalars") == \
        [[pytest.approx(v)] for v in expected_ms]
    assert [v[0] for v in column(batches["/stats/lines_per_scan"], "Scalars:scalars")] == expected_lines
    first_ids = column(batches["/map/points"], "Points2D:class_ids")[0]
    assert sum(1 for c in first_ids if c > 0) == expected_classified > 0
    assert 0 in first_ids  # outliers are grey (class 0)
    labels = column(batches["/map/lines"], "LineStrips2D:labels")[0]
    assert labels and labels[0] == "L0"
    texts = column(batches["/log"], "TextLog:text")
    assert [t[0] for t in texts] == ["reconnect: port reopened", "error: crc storm"]
    seqs = column(batches["/map/points"], "scan")
    assert seqs == list(range(12))

    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    assert [r.application_id for r in reader.recordings()] == ["scanlines"]
    assert len(reader.blueprints()) == 1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_listens_on_loopback_only():
    import psutil

    port = free_port()
    sink = RerunSink("serve", port=port)
    sink.open()
    try:
        assert sink.serve_url == f"rerun+http://127.0.0.1:{port}/proxy"
        sc = world_scans(1)[0]
        sink.publish(sc, extract_lines(sc.ranges, sc.angles, seed=0),
                     ScanStats(0.001, time.time(), 0))
        listening = [c.laddr for c in psutil.Process().net_connections("tcp")
                     if c.status == psutil.CONN_LISTEN and c.laddr.port == port]
        assert listening and all(addr.ip == "127.0.0.1" for addr in listening)
    finally:
        sink.close()


def test_bad_mode_is_rejected():
    with pytest.raises(ValueError, match="spawn, connect, serve or save"):
        RerunSink("browser")
