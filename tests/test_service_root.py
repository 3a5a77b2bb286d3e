"""The service's joints (issue 10): one composition root for run and replay, one set of
option checks, one ConfigError, Zenoh's own endpoint parser, no command importing another."""

from __future__ import annotations

import ast
import json
import socket
from pathlib import Path

import pytest
import zenoh

from service import app
from service.cli import build_parser, main
from service.config import from_sources
from service.sinks import Sink
from tests._helpers import REPO, free_port

# -- one composition root -----------------------------------------------------------------

class ProbeSink(Sink):
    """An output added the way a ROS 2 or MCAP one would be: collects what it is given and
    sets ``stop`` (if any) after ``enough`` scans."""

    name = "probe"

    def __init__(self, cfg, stop=None, enough: int = 3) -> None:
        self.cfg, self.stop, self.enough = cfg, stop, enough
        self.sequences: list[int] = []
        self.opened = self.closed = False

    def open(self) -> None:
        self.opened = True

    def publish(self, scan, lines, stats) -> None:
        self.sequences.append(scan.sequence)
        if self.stop is not None and len(self.sequences) >= self.enough:
            self.stop.set()

    def close(self) -> None:
        self.closed = True


def write_carmen(path: Path, n_scans: int) -> None:
    """A CARMEN log of ``n_scans`` 181-beam scans of a wall 2 m ahead, 0.1 s apart."""
    import numpy as np

    angles = np.linspace(0.0, np.pi, 181)
    ranges = np.minimum(2.0 / np.maximum(np.sin(angles), 1e-3), 7.5)
    text = " ".join(f"{r:.3f}" for r in ranges)
    with path.open("w") as fh:
        for i in range(n_scans):
            t = 1000.0 + 0.1 * i
            fh.write(f"FLASER 181 {text} 0 0 0 0 0 0 {t:.6f} host {t:.6f}\n")


@pytest.mark.timeout(120)
def test_run_and_replay_build_their_sinks_through_the_one_root_and_a_new_output_plugs_in(
        tmp_path, monkeypatch, capsys):
    """An output appended to ``app.OUTPUTS`` (no change to run or replay) is built from the
    same options, described, fed and reported by both commands, beside the Zenoh sink both
    build the same way from the same flags."""
    import threading

    from service.commands.run import run_service
    from service.warmup import FAIL_ENV

    monkeypatch.setenv(FAIL_ENV, "1")  # no numba child: the interpreted kernel is enough here
    stop = threading.Event()
    probes: list[ProbeSink] = []

    def build(cfg):
        probes.append(ProbeSink(cfg, stop))
        return probes[-1]

    def describe(cfg, sink):
        return [f"probe: sensor {cfg.sensor}, method {cfg.method}, "
                f"{'opened' if sink is not None and sink.opened else 'no sink'}"]

    monkeypatch.setattr(app, "OUTPUTS", (*app.OUTPUTS, app.Output("probe", build, describe)))
    options = ["--sensor", "probe1", "--method", "iepf", "--rerun", "off", "--publish-scan", "false"]

    run_port = free_port()
    run_args = build_parser().parse_args(["run", *options, "--listen", f"tcp/127.0.0.1:{run_port}"])
    assert run_service(from_sources(run_args), stop) == 0
    run_out = capsys.readouterr().out

    log = tmp_path / "wall.clf"
    write_carmen(log, 8)
    replay_port = free_port()
    assert main(["replay", str(log), "--speed", "max", *options,
                 "--listen", f"tcp/127.0.0.1:{replay_port}"]) == 0
    replay_out = capsys.readouterr().out

    assert len(probes) == 2
    run_probe, replay_probe = probes
    assert run_probe.cfg.sensor == replay_probe.cfg.sensor == "probe1"
    assert run_probe.cfg.method == replay_probe.cfg.method == "iepf"
    assert len(run_probe.sequences) >= 3 and replay_probe.sequences == list(range(8))
    assert run_probe.closed and replay_probe.closed
    for prog, out, port, probe in (("scanlines run", run_out, run_port, run_probe),
                                   ("scanlines replay", replay_out, replay_port, replay_probe)):
        assert f"{prog}: probe: sensor probe1, method iepf, opened\n" in out, out
        assert f"{prog}: zenoh: listening on tcp/127.0.0.1:{port}\n" in out, out
        assert (f"{prog}: zenoh: publishing probe1/lines (application/json), probe1/scan, "
                "probe1/status; liveliness probe1/alive") in out.replace("scanlines/probe1", "probe1")
        report = next(line for line in out.splitlines() if "scans processed;" in line)
        assert f"probe delivered {len(probe.sequences)}, failed 0, dropped 0" in report
        assert "zenoh delivered" in report and "rerun" not in report


def test_the_commands_wire_no_pipeline_of_their_own():
    """run and replay leave the assembly to service.app: neither builds a Pipeline,
    an extractor or a sink itself."""
    for command in ("run", "replay"):
        text = (REPO / "service" / "commands" / f"{command}.py").read_text()
        for piece in ("Pipeline(", "LineExtractor(", "NumbaWarmup(", "ZenohSink(", "RerunSink(",
                      "ShutdownSignals(", "report_delivery("):
            assert piece not in text, f"{command}.py builds {piece} itself"


def _imports(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


#: Private names the service may take from another package (none): (file, module, name).
KNOWN_PRIVATE: set[tuple[str, str, str]] = set()


def test_no_service_module_imports_a_command_or_a_private_name_of_another_module():
    offences = []
    for path in sorted((REPO / "service").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        for module, names in _imports(path):
            if module.startswith("service.commands") and rel != "service/cli.py":
                offences.append(f"{rel}: imports {module}")
            top = module.split(".")[0]
            if top in ("driver", "mapping", "fixtures", "service"):
                private = [n for n in names if n.startswith("_")]
                private += [p for p in module.split(".") if p.startswith("_") and p != "__init__"]
                private = [n for n in private if (rel, module, n) not in KNOWN_PRIVATE]
                if private:
                    offences.append(f"{rel}: imports {', '.join(private)} from {module}")
    assert offences == []


# -- one ConfigError, one set of checks ---------------------------------------------------

def test_one_config_error_class():
    import driver.errors
    import service.config
    import service.validators

    assert service.config.ConfigError is driver.errors.ConfigError
    assert issubclass(service.validators.OptionError, driver.errors.ConfigError)
    assert driver.errors.ConfigError.exit_code == 2


def _usage_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2
    (line,) = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    return line


@pytest.mark.parametrize(("option", "value", "accepted"), [
    ("baud", "115200", "9600, 19200, 38400, 500000"),
    ("variant", "270/1", "180/1, 180/0.5, 100/1, 100/0.5, 100/0.25"),
    ("units", "inch", "mm, cm"),
])
def test_every_command_and_the_toml_file_reject_a_value_with_the_same_words(
        option, value, accepted, capsys, tmp_path):
    """run's flag, its TOML key, record's flag and scan's and emulate's argparse types go
    through one check: the same detail, naming the option and the accepted values."""
    from service.config import load_toml

    detail = f"invalid value {value!r}; accepted: {accepted}"
    with pytest.raises(ValueError) as flag:
        from_sources(build_parser().parse_args(["run", f"--{option}", value]))
    assert str(flag.value) == f"--{option}: {detail}"
    toml = tmp_path / "bad.toml"
    toml.write_text(f'{option} = "{value}"\n' if option != "baud" else f"baud = {value}\n")
    with pytest.raises(ValueError) as file:
        from_sources(file_values=load_toml(toml))
    assert str(file.value) == f"--{option}: " + (detail if option != "baud" else
                                                  f"invalid value {int(value)}; accepted: {accepted}")
    assert main(["record", "--port", "/dev/null", "--out", str(tmp_path / "x.raw"),
                 f"--{option}", value]) == 2
    assert f"scanlines record: error: --{option}: {detail}" in capsys.readouterr().err
    for command in ("scan", "emulate"):
        line = _usage_error([command, f"--{option}", value], capsys)
        assert line.endswith(f"error: argument --{option}: {detail}"), line


def test_measuring_mode_one_check_replay_wants_distances_emulate_takes_every_mode(capsys):
    from driver.scan import MeasuringMode
    from service.commands.replay import parse_measuring_mode

    assert parse_measuring_mode("04h") is MeasuringMode.FIELDS_16M
    with pytest.raises(ValueError, match="--measuring-mode: invalid value '0x3f'; accepted: 0x00"):
        parse_measuring_mode("0x3f")
    args = build_parser().parse_args(["emulate", "--measuring-mode", "0x3f"])
    assert args.measuring_mode is MeasuringMode.REFLECTIVITY
    line = _usage_error(["emulate", "--measuring-mode", "7"], capsys)
    assert "argument --measuring-mode: invalid value '7'; accepted: 0x00, " in line
    assert "3Fh reflectivity" in line


# -- Zenoh endpoints: Zenoh's parser, and what a session accepts --------------------------

def zenoh_listens(endpoint: str) -> bool:
    """Whether a real Zenoh peer session opens listening on ``endpoint`` (loopback, no
    scouting)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    try:
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        session = zenoh.open(conf)
    except Exception:  # noqa: BLE001 - zenoh raises its own error type
        return False
    session.close()
    return True


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:0", "tcp/localhost:0", "tcp/[::1]:0", "tcp/127.0.0.1:0?x=1",
    "udp/127.0.0.1:0", "ws/127.0.0.1:0",
    "tcp/127.0.0.1", "tcp/127.0.0.1:", "tcp/127.0.0.1:99999", "tcp/127.0.0.1:65536",
    "tcp/127.0.0.1:x", "TCP/127.0.0.1:0", "127.0.0.1:0", "tcp/", "tcp", "/127.0.0.1:0",
])
def test_the_endpoint_check_agrees_with_what_zenoh_listens_on(endpoint):
    from service.zenoh_config import endpoint_ok

    if endpoint == "tcp/[::1]:0" and not socket.has_ipv6:
        pytest.skip("no IPv6")
    assert endpoint_ok(endpoint) is zenoh_listens(endpoint)


def test_a_path_endpoint_is_left_to_zenoh(tmp_path):
    from service.zenoh_config import endpoint_ok

    endpoint = f"unixsock-stream/{tmp_path / 'z.sock'}"
    assert endpoint_ok(endpoint) and zenoh_listens(endpoint)
