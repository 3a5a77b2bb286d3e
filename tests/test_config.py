"""Settings: defaults < TOML file < flags; bad values name the option and what it accepts."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from service.config import (
    DEFAULT_ENDPOINT,
    OPTIONS,
    ConfigError,
    RerunTarget,
    ServiceConfig,
    add_arguments,
    from_sources,
    load_toml,
)


def parse(argv: list[str]) -> ServiceConfig:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return from_sources(p.parse_args(argv))


def test_defaults_are_safe():
    c = parse([])
    assert c.port is None and c.effective_baud == 500000  # the built-in emulator
    assert c.listen == (DEFAULT_ENDPOINT,) and c.connect == ()
    assert c.sensor == "lms0" and c.prefix == "scanlines" and c.method == "wsac"
    assert c.variant == "180/0.5" and c.variant_degrees == (180, 0.5)
    assert c.rerun == RerunTarget("auto")
    assert parse(["--port", "/dev/ttyUSB0"]).effective_baud == 38400


def test_flags_win_over_the_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('port = "/dev/ttyS1"\nbaud = 19200\nsensor = "rear"\n'
                 'listen = ["tcp/127.0.0.1:7500"]\nrerun = "save run.rrd"\n'
                 'status_interval = 2.5\npublish-scan = false\n')
    c = parse(["--config", str(f), "--baud", "500000", "--rerun", "off"])
    assert c.port == "/dev/ttyS1" and c.sensor == "rear" and c.status_interval == 2.5
    assert c.baud == 500000 and c.rerun.mode == "off"
    assert c.listen == ("tcp/127.0.0.1:7500",) and c.publish_scan is False
    c2 = parse(["--config", str(f)])
    assert c2.rerun == RerunTarget("save", path="run.rrd")


def test_every_option_is_settable_in_the_file(tmp_path):
    assert {o.name for o in OPTIONS} >= {"port", "baud", "variant", "units", "method", "sensor",
                                         "listen", "connect", "zenoh-config", "rerun"}
    f = tmp_path / "z.json5"
    f.write_text("{}")
    toml = (f'port = "p"\nbaud = 9600\nvariant = "100/0.25"\nunits = "cm"\nmethod = "iepf"\n'
            f'sensor = "s"\nprefix = "lab/robot1"\nlisten = "tcp/127.0.0.1:1"\nconnect = ["tcp/127.0.0.1:2"]\n'
            f'zenoh-config = "{f}"\npublish-scan = true\nrerun = ["serve", "9999"]\nstatus-interval = 1\n')
    (tmp_path / "all.toml").write_text(toml)
    c = from_sources(None, load_toml(tmp_path / "all.toml"))
    assert (c.port, c.baud, c.variant, c.units, c.method, c.sensor, c.prefix) == (
        "p", 9600, "100/0.25", "cm", "iepf", "s", "lab/robot1")
    assert c.listen == ("tcp/127.0.0.1:1",) and c.connect == ("tcp/127.0.0.1:2",)
    assert c.zenoh_config == str(f) and c.rerun == RerunTarget("serve", port=9999)


@pytest.mark.parametrize(("argv", "needle"), [
    (["--baud", "115200"], "--baud: invalid value '115200'; accepted: 9600, 19200, 38400, 500000"),
    (["--variant", "270/1"], "--variant: invalid value '270/1'; accepted: 100/0.25, 100/0.5, 100/1, 180/0.5, 180/1"),
    (["--units", "inch"], "--units: invalid value 'inch'; accepted: mm, cm"),
    (["--method", "hough"], "--method: invalid value 'hough'; accepted: wsac, smsm, iepf"),
    (["--sensor", "a/b"], "--sensor: invalid value 'a/b'"),
    (["--sensor", "*"], "--sensor: invalid value '*'"),
    (["--listen", "127.0.0.1:7447"], "--listen: invalid endpoint '127.0.0.1:7447'"),
    (["--listen", "tcp/127.0.0.1:99999"], "--listen: invalid endpoint 'tcp/127.0.0.1:99999'"),
    (["--connect", "tcp/127.0.0.1:x"], "--connect: invalid endpoint 'tcp/127.0.0.1:x'"),
    (["--connect", "tcp/127.0.0.1"], "--connect: invalid endpoint 'tcp/127.0.0.1'"),
    (["--rerun", "browser"], "--rerun: invalid value 'browser'; accepted: auto, spawn, connect URL"),
    (["--rerun", "save"], "--rerun save: needs exactly one FILE"),
    (["--rerun", "connect", "http://x"], "--rerun connect: invalid URL"),
    (["--zenoh-config", "/no/such.json5"], "--zenoh-config: file not found"),
    (["--status-interval", "0"], "--status-interval: invalid value '0'"),
])
def test_bad_values_name_the_option_and_the_accepted_values(argv, needle):
    with pytest.raises(ConfigError) as err:
        parse(argv)
    assert needle in str(err.value)
    assert err.value.exit_code == 2


def test_bad_file_values_and_unknown_keys(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("baud = 1234\n")
    with pytest.raises(ConfigError, match="--baud: invalid value 1234"):
        parse(["--config", str(f)])
    f.write_text("bawd = 9600\n")
    with pytest.raises(ConfigError, match="unknown key 'bawd'.*accepted: port, baud"):
        parse(["--config", str(f)])
    f.write_text("baud = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse(["--config", str(f)])
    with pytest.raises(ConfigError, match="--config: file not found"):
        parse(["--config", str(tmp_path / "missing.toml")])


def test_auto_rerun_follows_the_display():
    assert RerunTarget("auto").resolved({"DISPLAY": ":0"}).mode == "spawn"
    assert RerunTarget("auto").resolved({"WAYLAND_DISPLAY": "wayland-0"}).mode == "spawn"
    assert RerunTarget("auto").resolved({}).mode == "serve"
    assert RerunTarget("save", path="x").resolved({}).mode == "save"


@pytest.mark.timeout(60)
def test_cli_bad_value_is_one_line_exit_2():
    proc = subprocess.run([sys.executable, "-m", "service.cli", "run", "--baud", "12"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--baud: invalid value '12'; accepted: 9600, 19200, 38400, 500000" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.timeout(60)
def test_run_help_explains_each_flag_with_its_default():
    proc = subprocess.run([sys.executable, "-m", "service.cli", "run", "--help"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    for opt in OPTIONS:
        assert f"--{opt.name}" in text
    assert text.count("(default:") >= len(OPTIONS)


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/0.0.0.0:0",
                                      "tls/robot.local:7447", "udp/10.0.0.2:7447",
                                      "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream/tmp/z.sock"])
def test_good_endpoints_pass(endpoint):
    assert parse(["--connect", endpoint]).connect == (endpoint,)


def test_run_prints_a_listen_command_that_reaches_a_non_default_endpoint():
    from service.commands.run import describe_outputs

    default = describe_outputs(parse(["--rerun", "off"]), [])
    assert any(line.endswith("scanlines listen --sensor lms0") for line in default)
    moved = describe_outputs(parse(["--rerun", "off", "--listen", "tcp/0.0.0.0:17447"]), [])
    assert any("scanlines listen --sensor lms0 --connect tcp/127.0.0.1:17447" in line for line in moved)
