"""Settings: defaults < TOML file < flags; bad values name the option and what it accepts."""

from __future__ import annotations

import argparse
import re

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
from tests._helpers import cli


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
    (["--variant", "270/1"], "--variant: invalid value '270/1'; accepted: 180/1, 180/0.5, 100/1, 100/0.5, 100/0.25"),
    (["--units", "inch"], "--units: invalid value 'inch'; accepted: mm, cm"),
    (["--method", "hough"], "--method: invalid value 'hough'; accepted: wsac, smsm, iepf"),
    (["--sensor", "a/b"], "--sensor: invalid value 'a/b'"),
    (["--sensor", "*"], "--sensor: invalid value '*'"),
    (["--listen", "127.0.0.1:7447"], "--listen: invalid endpoint '127.0.0.1:7447'"),
    (["--listen", "tcp/127.0.0.1:99999"], "--listen: invalid endpoint 'tcp/127.0.0.1:99999'"),
    (["--connect", "tcp/127.0.0.1:x"], "--connect: invalid endpoint 'tcp/127.0.0.1:x'"),
    (["--connect", "tcp/127.0.0.1"], "--connect: invalid endpoint 'tcp/127.0.0.1'"),
    (["--rerun", "browser"], "--rerun: invalid value 'browser'; accepted: auto, spawn, connect:URL"),
    (["--rerun", "save"], "--rerun save: needs a FILE, as --rerun save:FILE"),
    (["--rerun", "connect:http://x"], "--rerun connect: invalid URL"),
    (["--rerun", "serve:99999"], "--rerun serve: invalid port '99999'; accepted: 1..65535"),
    (["--rerun", "off:now"], "--rerun off: takes no argument"),
    (["--status-interval", "inf"], "--status-interval: invalid value 'inf'"),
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
    with pytest.raises(ConfigError, match="--config: cannot read .*: Is a directory"):
        parse(["--config", str(tmp_path)])
    f.write_bytes(b'port = "\xff"\n')
    with pytest.raises(ConfigError, match="is not valid TOML: not UTF-8 text at byte 8"):
        parse(["--config", str(f)])


def test_auto_rerun_follows_the_display():
    assert RerunTarget("auto").resolved({"DISPLAY": ":0"}).mode == "spawn"
    assert RerunTarget("auto").resolved({"WAYLAND_DISPLAY": "wayland-0"}).mode == "spawn"
    assert RerunTarget("auto").resolved({}).mode == "serve"
    assert RerunTarget("save", path="x").resolved({}).mode == "save"


@pytest.mark.timeout(60)
def test_cli_bad_value_is_one_line_exit_2():
    proc = cli("run", "--baud", "12")
    assert proc.returncode == 2
    assert "--baud: invalid value '12'; accepted: 9600, 19200, 38400, 500000" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.timeout(60)
def test_run_help_explains_each_flag_with_its_default():
    proc = cli("run", "--help")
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
    from service.app import describe_outputs

    default = describe_outputs(parse(["--rerun", "off"]), [])
    assert any(line.endswith("scanlines listen --sensor lms0") for line in default)
    moved = describe_outputs(parse(["--rerun", "off", "--listen", "tcp/0.0.0.0:17447"]), [])
    assert any("scanlines listen --sensor lms0 --connect tcp/127.0.0.1:17447" in line for line in moved)


# -- TOML values of the wrong type (issue 7, item 8) -------------------------------------

@pytest.mark.parametrize(("line", "needle"), [
    ("listen = 7447", "listen = 7447 is an integer; accepted: a string or an array of strings"),
    ("connect = 1", "connect = 1 is an integer; accepted: a string or an array of strings"),
    ("rerun = 5", "rerun = 5 is an integer; accepted: a string or an array of strings"),
    ("rerun = true", "rerun = true is true or false; accepted: a string or an array of strings"),
    ("baud = 500000.9", "baud = 500000.9 is a float; accepted: an integer (e.g. baud = 500000)"),
    ("baud = 500000.0", "baud = 500000.0 is a float; accepted: an integer"),
    ('baud = "500000"', 'baud = "500000" is a string; accepted: an integer'),
    ("baud = true", "baud = true is true or false; accepted: an integer"),
    ("status_interval = true", "status_interval = true is true or false; accepted: an integer or a float"),
    ('status-interval = "5"', 'status-interval = "5" is a string; accepted: an integer or a float'),
    ('sensor = ["a", "b"]', 'sensor = ["a", "b"] is an array of strings; accepted: a string'),
    ("port = 5", "port = 5 is an integer; accepted: a string"),
    ("variant = 180", "variant = 180 is an integer; accepted: a string"),
    ('units = ["mm"]', 'units = ["mm"] is an array of strings; accepted: a string'),
    ("method = 1.5", "method = 1.5 is a float; accepted: a string"),
    ("prefix = {a = 1}", "prefix = {\"a\": 1} is a table; accepted: a string"),
    ("zenoh-config = false", "zenoh-config = false is true or false; accepted: a string"),
    ("publish-scan = 1", "publish-scan = 1 is an integer; accepted: true or false"),
    ('publish_scan = "no"', 'publish_scan = "no" is a string; accepted: true or false'),
    ('listen = ["tcp/127.0.0.1:7447", 7448]', "is an array; accepted: a string or an array of strings"),
    ("listen = []", "--listen: no endpoint given; accepted: one or more Zenoh locators"),
    ("status_interval = inf", "--status-interval: invalid value inf; accepted: a number of seconds > 0"),
    ('port = ""', "--port: invalid value ''; accepted: a device path"),
    ("rerun = []", "--rerun: invalid value ''"),
    ('rerun = ["browser", "x"]', "--rerun: invalid value 'browser x'"),
])
def test_file_values_of_the_wrong_type_are_one_line_errors(tmp_path, line, needle):
    f = tmp_path / "robot.toml"
    f.write_text(line + "\n")
    with pytest.raises(ConfigError) as err:
        from_sources(None, load_toml(f))
    assert needle in str(err.value)
    assert "\n" not in str(err.value) and err.value.exit_code == 2


@pytest.mark.parametrize(("attr", "value", "needle"), [
    ("baud", 500000.9, "--baud: invalid value 500000.9"),
    ("baud", True, "--baud: invalid value True"),
    ("sensor", ["a", "b"], "--sensor: invalid value ['a', 'b']"),
    ("status_interval", True, "--status-interval: invalid value True"),
])
def test_the_checks_themselves_do_not_coerce(attr, value, needle):
    """Values that bypass the file's type check (a caller's own dict) are not coerced either."""
    opt = next(o for o in OPTIONS if o.attr == attr)
    with pytest.raises(ConfigError, match=re.escape(needle)):
        from_sources(None, {attr: (opt, value)})


def test_file_values_of_the_right_type_still_load(tmp_path):
    f = tmp_path / "ok.toml"
    f.write_text('status_interval = 2\nlisten = "tcp/127.0.0.1:7500"\nconnect = []\n'
                 'rerun = "save /var/log/x.rrd"\npublish_scan = false\nbaud = 19200\n')
    c = from_sources(None, load_toml(f))
    assert c.status_interval == 2.0 and c.listen == ("tcp/127.0.0.1:7500",) and c.connect == ()
    assert c.rerun == RerunTarget("save", path="/var/log/x.rrd")
    assert c.publish_scan is False and c.baud == 19200


def test_cli_strings_parse_as_before():
    c = parse(["--baud", "19200", "--status-interval", "2.5", "--publish-scan", "no",
               "--listen", "tcp/127.0.0.1:7500", "--listen", "tcp/127.0.0.1:7501"])
    assert c.baud == 19200 and c.status_interval == 2.5 and c.publish_scan is False
    assert c.listen == ("tcp/127.0.0.1:7500", "tcp/127.0.0.1:7501")


@pytest.mark.timeout(60)
def test_cli_wrong_toml_type_is_one_line_exit_2(tmp_path):
    f = tmp_path / "robot.toml"
    f.write_text("listen = 7447\n")
    proc = cli("run", "--config", str(f))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"scanlines run: error: --config {f}: listen = 7447 is an integer; accepted: a string "
        'or an array of strings (e.g. listen = ["tcp/127.0.0.1:7447"])']


# -- --rerun is one value (should-fix: it swallowed replay's FILE) --------------------------

@pytest.mark.parametrize(("flag", "target"), [
    ("off", RerunTarget("off")),
    ("serve:9877", RerunTarget("serve", port=9877)),
    ("serve", RerunTarget("serve")),
    ("save:run.rrd", RerunTarget("save", path="run.rrd")),
    ("save run.rrd", RerunTarget("save", path="run.rrd")),  # the old spelling, as one argument
    ("connect:rerun+http://127.0.0.1:9876/proxy",
     RerunTarget("connect", url="rerun+http://127.0.0.1:9876/proxy")),
])
def test_replay_rerun_takes_one_value_and_keeps_the_file(flag, target):
    from service.cli import build_parser

    args = build_parser().parse_args(["replay", "--rerun", flag, "capture.raw"])
    assert args.file == "capture.raw"
    assert from_sources(args).rerun == target


# -- help texts: a summary first, one list of variants (should-fix) ----------------------------

def help_text(command: str, capsys) -> str:
    from service.cli import build_parser

    with pytest.raises(SystemExit) as done:
        build_parser().parse_args([command, "--help"])
    assert done.value.code == 0
    return " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize(("command", "summary"), [
    ("scan", "scanlines scan: read scans from an LMS2xx and print them, one per line."),
    ("emulate", "scanlines emulate: run an emulated LMS2xx on a pseudo-terminal."),
])
def test_help_starts_with_the_commands_summary(command, summary, capsys):
    text = help_text(command, capsys)
    assert summary in text.split(" options: ")[0]  # the description, above the options


@pytest.mark.parametrize("command", ["run", "replay", "scan", "emulate"])
def test_every_command_lists_the_variants_in_the_drivers_order(command, capsys):
    from driver.scan import VARIANTS as DRIVER_VARIANTS

    listed = ", ".join(f"{a}/{r / 100:g}" for a, r in DRIVER_VARIANTS)
    assert listed == "180/1, 180/0.5, 100/1, 100/0.5, 100/0.25"
    assert listed in help_text(command, capsys)
