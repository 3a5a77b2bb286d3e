"""RerunSink: a saved recording read back with Rerun's own reader; serve binds loopback only."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

from driver.scan import DeviceConfig, Reason, Scan
from fixtures.world import NoiseModel, paper_world, poses_along_path, simulate_scan
from mapping import extract_lines
from service.sinks import DeviceEvent, ScanStats
from service.sinks.rerun_sink import RerunSink, class_ids
from tests._helpers import REPO, free_port

pytestmark = pytest.mark.timeout(60)

#: The README's screenshot. The suite checks its rendering in a temporary folder and writes
#: nothing here; ``python -m tests.test_rerun_sink --write`` (from the checkout) takes a new
#: one: that command sets this environment variable for the test.
SCREENSHOT = REPO / "docs" / "screenshot.png"
WRITE_SCREENSHOT_ENV = "SCANLINES_UPDATE_SCREENSHOT"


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
    for entity in ("/map/laser/points", "/map/laser/lines", "/stats/processing_ms", "/stats/lines_per_scan"):
        assert rows[entity] == 12, entity
        assert {"scan", "sensor_time"} <= timelines[entity]
    assert rows["/log"] == 2
    for static in ("/map:static", "/map/laser/origin:static", "/stats/processing_ms:static"):
        assert static in rows
    assert column(batches["/stats/processing_ms"], "Scalars:scalars") == \
        [[pytest.approx(v)] for v in expected_ms]
    assert [v[0] for v in column(batches["/stats/lines_per_scan"], "Scalars:scalars")] == expected_lines
    first_ids = column(batches["/map/laser/points"], "Points2D:class_ids")[0]
    assert sum(1 for c in first_ids if c > 0) == expected_classified > 0
    assert 0 in first_ids  # outliers are grey (class 0)
    labels = column(batches["/map/laser/lines"], "LineStrips2D:labels")[0]
    assert labels and labels[0] == "L0"
    texts = column(batches["/log"], "TextLog:text")
    assert [t[0] for t in texts] == ["reconnect: port reopened", "error: crc storm"]
    seqs = column(batches["/map/laser/points"], "scan")
    assert seqs == list(range(12))

    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    assert [r.application_id for r in reader.recordings()] == ["scanlines"]
    assert len(reader.blueprints()) == 1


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


def rerun_binary() -> str:
    import os

    import rerun_cli

    # The real viewer binary, not the `rerun` console script: terminating the Python
    # wrapper would leave the binary running (../shared/notes/zenoh-rerun.md).
    return os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")


def vulkan_icd_files(env: Mapping[str, str]) -> list[Path]:
    """The Vulkan driver manifests (ICD JSON files) the Vulkan loader would find with ``env``.

    Follows the loader's search order on Linux: ``VK_DRIVER_FILES`` / ``VK_ICD_FILENAMES``
    (files or folders) replace the search; otherwise ``vulkan/icd.d`` under the XDG config
    and data folders and ``/etc``. lavapipe (Debian's ``mesa-vulkan-drivers``) installs
    ``/usr/share/vulkan/icd.d/lvp_icd.<arch>.json``.
    """
    def manifests(entries: list[Path]) -> list[Path]:
        found = []
        for e in entries:
            if e.is_dir():
                found.extend(sorted(e.glob("*.json")))
            elif e.suffix == ".json" and e.is_file():
                found.append(e)
        return found

    explicit = env.get("VK_DRIVER_FILES") or env.get("VK_ICD_FILENAMES")
    if explicit:
        return manifests([Path(x) for x in explicit.split(":") if x])
    home = Path(env.get("HOME", "/nonexistent"))
    roots = [env.get("XDG_CONFIG_HOME") or str(home / ".config"),
             *(env.get("XDG_CONFIG_DIRS") or "/etc/xdg").split(":"), "/etc",
             env.get("XDG_DATA_HOME") or str(home / ".local/share"),
             *(env.get("XDG_DATA_DIRS") or "/usr/local/share:/usr/share").split(":")]
    extra = [Path(x) for x in env.get("VK_ADD_DRIVER_FILES", "").split(":") if x]
    return manifests([Path(r) / "vulkan" / "icd.d" for r in roots if r] + extra)


#: What the 0.41 viewer prints when wgpu finds no adapter it can render with.
RENDER_FAILURE = "Failed to get render context"


def viewer_skip_reason(returncode: int | None, log_text: str, icds: list[Path]) -> str | None:
    """Why the headless viewer cannot run on this machine, or None if its state is no excuse.

    Only a viewer that has exited without a Vulkan driver present is a machine that cannot
    render (the test skips); with a driver present, or a viewer still running, whatever went
    wrong is a failure to report, not to skip.
    """
    if returncode is None or icds:
        return None
    panic = next((ln.strip() for ln in log_text.splitlines() if RENDER_FAILURE in ln), None)
    why = panic or f"it exited with status {returncode}: {log_text[-300:].strip()}"
    return (f"the headless Rerun viewer cannot render here: no Vulkan driver (ICD) found and {why} "
            f"(apt-get install mesa-vulkan-drivers to run this check)")


def test_viewer_skip_reason_only_excuses_a_machine_without_vulkan(tmp_path):
    icd_dir = tmp_path / "vulkan" / "icd.d"
    icd_dir.mkdir(parents=True)
    assert vulkan_icd_files({"XDG_DATA_DIRS": str(tmp_path), "HOME": str(tmp_path)}) == []
    (icd_dir / "lvp_icd.x86_64.json").write_text("{}")
    icds = vulkan_icd_files({"XDG_DATA_DIRS": str(tmp_path), "HOME": str(tmp_path)})
    assert icds == [icd_dir / "lvp_icd.x86_64.json"]
    assert vulkan_icd_files({"VK_DRIVER_FILES": str(icds[0])}) == icds
    assert vulkan_icd_files({"VK_ICD_FILENAMES": str(tmp_path / "none.json"),
                             "XDG_DATA_DIRS": str(tmp_path)}) == []

    panic = f"thread 'main' panicked at '{RENDER_FAILURE}'\nre_viewer/src/app/mod.rs:1425\n"
    reason = viewer_skip_reason(102, panic, [])
    assert reason and RENDER_FAILURE in reason and "mesa-vulkan-drivers" in reason
    assert "status 101" in viewer_skip_reason(101, "something else", [])
    assert viewer_skip_reason(102, panic, icds) is None  # a driver is there: a real failure
    assert viewer_skip_reason(None, panic, []) is None   # still running: nothing to excuse


@pytest.fixture
def process_group(tmp_path):
    """Start commands in their own process groups with TMPDIR inside ``tmp_path``; at the end
    each still running gets SIGTERM (so the daemon removes its emulator's pty folder and the
    viewer its data folder), then SIGKILL after 10 s."""
    import os
    import signal
    import subprocess

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    started: list[subprocess.Popen] = []

    def start(cmd: list[str], **kw) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, env={**os.environ, "TMPDIR": str(tmp)},
                                start_new_session=True, **kw)
        started.append(proc)
        return proc

    start.tmp = tmp  # type: ignore[attr-defined]
    yield start
    for proc in started:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
    for proc in started:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_visual_check_headless_viewer_screenshot(tmp_path, process_group):
    """The real viewer (headless, lavapipe) shows a `scanlines run` stream: its views, and a
    screenshot (in tmp_path) with the readings coloured by line; writes the README's
    docs/screenshot.png only when asked (``python -m tests.test_rerun_sink --write``)."""
    import os
    import shutil
    import signal
    import subprocess
    import sys

    from rerun.experimental import ViewerClient

    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    log_path = tmp_path / "viewer.log"
    # The daemon starts first, with no viewer there: it must run at full rate without
    # buffering for it, then stream to the viewer once one appears.
    zport = free_port()
    daemon = process_group([sys.executable, "-m", "service.cli", "run", "--rerun", f"connect:{url}",
                            "--listen", f"tcp/127.0.0.1:{zport}", "--sensor", "lms0"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    daemon_out: list[str] = []
    reader = threading.Thread(target=lambda: daemon_out.extend(daemon.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not any("no viewer at" in ln for ln in daemon_out):
        assert daemon.poll() is None, "".join(daemon_out)
        time.sleep(0.1)
    assert any("no viewer at" in ln for ln in daemon_out), "".join(daemon_out)
    with open(log_path, "w") as log_file:
        viewer = process_group(
            [rerun_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
             "--memory-limit", "500MB", "--window-size", "1400x900", "--hide-welcome-screen"],
            stdout=log_file, stderr=subprocess.STDOUT)

    def skip_if_it_cannot_render() -> None:
        # The viewer may open its port and only then find it has nothing to render with.
        if viewer.poll() is None:
            try:
                viewer.wait(2)
            except subprocess.TimeoutExpired:
                return
        reason = viewer_skip_reason(viewer.returncode, log_path.read_text(), vulkan_icd_files(os.environ))
        if reason:
            pytest.skip(reason)

    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and viewer.poll() is None:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        assert viewer.poll() is None, "the viewer exited"
        client = ViewerClient.connect(url)

        def scans_in_viewer() -> int:
            state = client.get_state()
            for rec in state.recordings:
                for tl in rec.timelines:
                    if tl.name == "scan" and tl.end is not None:
                        return int(tl.end) - int(tl.start)
            return 0

        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and scans_in_viewer() < 60:
            assert daemon.poll() is None, "".join(daemon_out)
            time.sleep(0.25)
        state = client.get_state()
        shot = tmp_path / "screenshot.png"
        client.save_screenshot(str(shot))
    except Exception as exc:
        skip_if_it_cannot_render()
        raise AssertionError(f"viewer log: {log_path.read_text()[-2000:]}\n"
                             f"daemon: {''.join(daemon_out)}") from exc
    assert state.viewer_version.startswith("0.41")
    rec = state.recordings[0]
    assert "app_id=scanlines" in rec.location
    assert {t.name for t in rec.timelines} >= {"scan", "sensor_time"}
    assert scans_in_viewer() >= 60
    views = {v.name: v for v in state.views}
    assert views["Map"].view_class == "2D" and views["Map"].origin == "/map"
    assert views["World"].view_class == "2D" and views["World"].origin == "/world"
    assert views["Processing time (ms)"].view_class == "TimeSeries"
    assert views["Device log"].view_class == "TextLog"
    assert all(v.visible for v in views.values())
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000  # a rendered frame, not blank
    assert line_colours_in_map(shot, right=MAP_VIEW_RIGHT) >= 2, "the map shows no readings coloured by line"
    if os.environ.get(WRITE_SCREENSHOT_ENV) == "1":
        shutil.copyfile(shot, SCREENSHOT)
    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait(20) == 0, "".join(daemon_out)
    # A clean stop removes the emulator's pty folder.
    assert not list(process_group.tmp.glob("scanlines-emu-*"))


#: The Map view's right edge in a screenshot, as a fraction of the window's width: the
#: blueprint's columns are Map 3, World 3, time series 2 (a little margin off the border).
MAP_VIEW_RIGHT = 0.36


def line_colours_in_map(png: Path, min_pixels: int = 150, right: float = 0.58) -> int:
    """How many distinct colours (hue twelfths) of at least ``min_pixels`` coloured pixels the
    left ``right`` fraction of a viewer screenshot shows below its top bar: the readings
    coloured by their line (outliers and the background are grey, not vivid). The default,
    58 %, is the Map view of the blueprint before the World view (docs/screenshot.png, until
    it is taken anew); a fresh screenshot is checked on its Map view (MAP_VIEW_RIGHT)."""
    from PIL import Image

    hsv = np.asarray(Image.open(png).convert("HSV")).astype(int)
    height, width = hsv.shape[:2]
    view = hsv[int(0.06 * height):int(0.93 * height), :int(right * width)]
    # grey (outliers, background, labels) has no saturation; the palette's light and dark
    # colours (pink, olive: tracks' colours too) are not as saturated or bright as its reds
    vivid = (view[..., 1] > 60) & (view[..., 2] > 60)
    counts = np.bincount(view[..., 0][vivid] * 12 // 256, minlength=12)
    return int(np.count_nonzero(counts >= min_pixels))


def test_the_readme_screenshot_shows_lines_in_colour():
    """The committed screenshot passes the same rendering check as a fresh one."""
    assert line_colours_in_map(SCREENSHOT) >= 2


if __name__ == "__main__":  # pragma: no cover - the README's screenshot, on request
    import os
    import sys

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.test_rerun_sink --write   (takes docs/screenshot.png anew)")
    os.environ[WRITE_SCREENSHOT_ENV] = "1"
    sys.exit(pytest.main([f"{__file__}::test_visual_check_headless_viewer_screenshot", "-q"]))
