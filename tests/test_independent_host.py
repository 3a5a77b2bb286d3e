"""benchmarks/independent_host.py: a host written from the protocol sheet alone (no driver
code) runs start/stream/stop at 500 kBd 180/0.5 against the emulator without a failure."""

from __future__ import annotations

import pytest

from fixtures.emulator import DeviceSettings, Emulator
from tests._helpers import REPO, benchmark_script


@pytest.fixture(scope="module")
def independent_host():
    with benchmark_script("independent_host") as module:
        yield module


def test_the_host_imports_nothing_of_the_project():
    source = (REPO / "benchmarks" / "independent_host.py").read_text()
    imports = [line.split()[1] for line in source.splitlines()
               if line.startswith(("import ", "from "))]
    assert not {name.split(".")[0] for name in imports} & {"driver", "fixtures", "service",
                                                           "mapping"}


def test_the_hosts_crc_is_the_sheets(independent_host):
    # The sheet's worked example: "request status" 02 00 01 00 31 -> 15 12 on the wire.
    assert independent_host.telegram(b"\x31") == bytes.fromhex("02 00 01 00 31 15 12")


@pytest.mark.parametrize("in_flight", ["cut", "finish"])
def test_start_stream_stop_at_500k_without_a_failure(independent_host, in_flight):
    with Emulator(DeviceSettings(request_in_flight=in_flight)) as emu:
        assert emu.wait_for(lambda e: not e.booting, timeout=5.0)
        report = independent_host.run_host(emu.path, runs=3, scans=10)
        assert report.runs == 3
        assert report.failed == 0, report.text()
        assert len(report.periods) == 3 * 9
        assert emu.baud == 9600  # each run put the device back where it found it
        assert emu.stats.dropped_requests == 0
