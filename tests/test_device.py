"""The sans-I/O device model, driven with a virtual clock: exact bytes, timing, state, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driver import messages as m
from driver.framing import Ack, CorruptTelegram, Nak, Telegram, TelegramDecoder, encode_request
from driver.scan import MeasuringMode, Units, Variant, decode_scan
from fixtures.device import Device, DeviceSettings, Faults, garble
from fixtures.world import NoiseModel, paper_world, raycast

FAST = dict(boot_delay=0.0, mode_switch_delay=0.01)


def H(text: str) -> bytes:
    return bytes.fromhex(text)


class Host:
    """The host end of the line, in virtual time: sends requests, collects timed bytes."""

    def __init__(self, device: Device, t: float = 0.0, baud: int | None = None) -> None:
        self.dev = device
        self.t = t
        self.baud = baud  # the host UART's rate; None = always the device's
        self.log: list[tuple[float, bytes]] = []

    def send(self, data: bytes | m.Request) -> None:
        if isinstance(data, m.Request):
            data = data.encode()
        self.dev.receive(data, self.t, self.baud)

    def run(self, seconds: float, step: float = 0.001) -> bytes:
        """Advance ``seconds`` in steps of ``step``; the bytes received meanwhile."""
        out = bytearray()
        end = self.t + seconds
        while self.t < end - 1e-12:
            self.t = min(end, self.t + step)
            chunk = self.dev.transmit(self.t, self.baud)
            if chunk:
                self.log.append((self.t, chunk))
                out += chunk
        return bytes(out)

    def ask(self, request, seconds: float = 0.2) -> bytes:
        self.send(request)
        return self.run(seconds)

    def events(self, seconds: float, decoder: TelegramDecoder | None = None):
        dec = decoder or TelegramDecoder()
        return dec.feed(self.run(seconds)) + dec.expire()


def booted(**settings) -> Host:
    dev = Device(DeviceSettings(**{**FAST, **settings}))
    host = Host(dev)
    host.run(0.1)  # the 90h
    host.log.clear()
    return host


def telegrams(events, code: int | None = None) -> list[Telegram]:
    return [e for e in events if isinstance(e, Telegram) and (code is None or e.command == code)]


# ------------------------------------------------------------------- power-up

def test_power_up_sends_90h_at_9600_after_boot_delay():
    dev = Device(DeviceSettings(boot_delay=0.2))
    host = Host(dev)
    assert host.run(0.199) == b""
    out = host.run(0.1)
    assert out == H("02 80 17 00 90") + b"LMS200;301063;V02.10 " + H("10 63 5E")
    assert dev.baud == 9600 and dev.mode == 0x25
    first, last = host.log[0][0], host.log[-1][0]
    # 29 bytes at 9600 Bd, 1.0417 ms each.
    assert first >= 0.2 + 1.0 / 960 - 1e-9
    assert last == pytest.approx(0.2 + 29 / 960, abs=0.0015)


def test_requests_are_ignored_while_booting():
    dev = Device(DeviceSettings(boot_delay=0.5))
    host = Host(dev)
    host.send(m.RequestStatus())
    assert host.run(0.3) == b""
    assert dev.stats.ignored_requests == 1


# ------------------------------------------------------------ exact replies

@pytest.mark.parametrize("request_bytes, reply", [
    # examples of the protocol sheet, verified there against the telegram listing
    ("02 00 02 00 20 25 35 08", "02 80 03 00 A0 00 10 16 0A"),
    ("02 00 05 00 3B B4 00 32 00 3B 1F", "02 80 07 00 BB 01 B4 00 32 00 10 03 9D"),
    ("02 00 01 00 32 16 12", "02 80 02 00 B2 10 3F 13"),
    ("02 00 01 00 3A 1E 12", "02 80 17 00 BA 4C 4D 53 32 30 30 3B 33 30 31 30 36 33 3B 56 30 "
                             "32 2E 31 30 20 10 22 61"),
    ("02 00 01 00 10 34 12", "02 80 02 00 91 10 79 30"),
    (encode_request(0x55).hex(), "02 80 02 00 92 10 7F 33"),  # unknown command
    (encode_request(0x30, b"\x05").hex(), "02 80 02 00 92 10 7F 33"),  # unsupported 30h mode
    (encode_request(0x20, b"\x29\x01\x00\x05\x00").hex(),
     "02 80 02 00 92 10 7F 33"),  # values with field values (BEh): not modelled
])
def test_ack_then_exact_reply(request_bytes, reply):
    host = booted()
    out = host.ask(H(request_bytes), 0.2)
    assert out[:1] == b"\x06"
    assert out[1:1 + len(H(reply))] == H(reply)
    if request_bytes.startswith("02 00 01 00 10"):  # reset: then 90h again
        assert out[1 + len(H(reply)):].startswith(H("02 80 17 00 90"))
    else:
        assert len(out) == 1 + len(H(reply))


def test_status_reply_is_b1_of_152_bytes_consistent_with_state():
    host = booted(initial_baud=38400, variant=(100, 25), units="cm", measuring_mode=4)
    out = host.ask(m.RequestStatus())
    assert out[:6] == H("06 02 80 9A 00 B1")
    assert len(out) == 1 + 160
    (tel,) = telegrams(TelegramDecoder().feed(out))
    status = m.parse_reply(tel)
    assert status.baud == 38400 and status.baud_word == 0x8019
    assert status.variant == Variant(100, 25)
    assert status.units == 0 and status.measuring_mode == 4
    assert status.operating_mode == 0x25
    assert status.firmware == "V02.10"
    assert status.revolution_period == pytest.approx(0.01332)


def test_ack_arrives_within_60_ms_and_reply_after_it():
    host = booted()
    host.send(m.RequestType())
    host.run(0.2)
    (t_ack, first), *_ = host.log
    assert first[:1] == b"\x06"
    assert t_ack - 0.1 < 0.06


def test_bad_crc_gets_a_nak_and_nothing_else():
    host = booted()
    bad = bytearray(m.RequestStatus().encode())
    bad[-1] ^= 0xFF
    assert host.ask(bytes(bad), 0.5) == b"\x15"
    assert host.dev.stats.naks_sent == 1


def test_other_address_gets_silence():
    host = booted()
    assert host.ask(m.RequestStatus().encode(address=5), 0.5) == b""
    bad = bytearray(m.RequestStatus().encode(address=5))
    bad[-1] ^= 0xFF
    assert host.ask(bytes(bad), 0.5) == b""


def test_request_cut_after_its_stx_is_counted_as_dropped():
    # The host was held up right after the first byte (seen on a loaded machine):
    # the device drops the request, and says so in its counters.
    host = booted()
    req = m.RequestStatus().encode()
    host.send(req[:1])
    host.run(0.009)
    host.send(req[1:])
    assert host.run(0.3) == b""
    assert host.dev.stats.dropped_requests == 1
    assert host.ask(req, 0.3)[:6] == H("06 02 80 9A 00 B1")
    assert host.dev.stats.dropped_requests == 1


def test_inter_byte_gaps_are_timed_by_arrival_not_by_when_the_caller_passes_the_bytes():
    # The caller's loop was held up 17 ms: it passes the request's bytes late, each
    # with the time it arrived (5 ms apart, within the 6 ms rule). Accepted.
    host = booted()
    req = m.RequestStatus().encode()
    t_arrived = host.t + 0.001
    host.run(0.020)  # the device's clock runs on meanwhile
    for i, byte in enumerate(req):
        host.dev.receive(byte.to_bytes(1, "little"), t_arrived + 0.005 * i)
    assert host.run(0.3)[:6] == H("06 02 80 9A 00 B1")
    assert host.dev.stats.dropped_requests == 0 and host.dev.stats.last_drop_reason == ""


def test_a_real_gap_over_the_rule_is_dropped_with_its_reason_even_when_passed_at_once():
    # Passed to the device together, but the bytes arrived 12.7 ms apart: dropped.
    host = booted()
    req = m.RequestStatus().encode()
    host.run(0.020)
    t = host.t - 0.015
    host.dev.receive(req[:3], t)
    host.dev.receive(req[3:], t + 0.0127)
    assert host.run(0.3) == b""
    st = host.dev.stats
    assert st.dropped_requests == 1
    assert st.last_drop_reason == "inter-byte gap 12.7 ms > 6.0 ms after 3 bytes of a request"
    assert st.last_drop_time == pytest.approx(t + 0.0127)
    assert host.ask(req, 0.3)[:6] == H("06 02 80 9A 00 B1")  # the next one is fine


def test_missed_requests_get_no_ack_and_no_reply():
    host = booted()
    host.dev.set_faults(Faults(missed_requests=2))
    req = m.RequestStatus().encode()
    assert host.ask(req, 0.3) == b""
    assert host.ask(req, 0.3) == b""
    assert host.ask(req, 0.3)[:6] == H("06 02 80 9A 00 B1")
    assert host.dev.stats.ignored_requests == 2


def test_device_with_another_address_answers_it():
    host = booted(address=5)
    assert host.ask(m.RequestStatus().encode(), 0.3) == b""
    out = host.ask(m.RequestStatus().encode(address=5), 0.3)
    assert out[:3] == H("06 02 85")


def test_request_with_a_gap_over_6ms_is_dropped():
    host = booted()
    req = m.RequestStatus().encode()
    host.send(req[:3])
    host.run(0.007)
    host.send(req[3:])
    assert host.run(0.3) == b""
    assert host.dev.stats.dropped_requests == 1
    # 5 ms gaps are fine.
    out = b""
    for i in range(len(req)):
        host.send(req[i:i + 1])
        out += host.run(0.005)
    assert (out + host.run(0.3))[:6] == H("06 02 80 9A 00 B1")


# -------------------------------------------------------------- mode switches

def test_mode_switch_takes_the_configured_time():
    host = booted(mode_switch_delay=0.25)
    host.send(m.SwitchMode.on_request())
    t_sent = host.t
    host.run(0.5)
    t_a0 = next(t for t, chunk in host.log if 0x02 in chunk)
    assert t_a0 - t_sent >= 0.25
    assert t_a0 - t_sent < 0.25 + 0.02


def test_requests_during_a_mode_switch_are_missed():
    host = booted(mode_switch_delay=0.2)
    host.send(m.SwitchMode.stream_all())
    host.run(0.05)
    host.send(m.RequestStatus())
    host.run(0.2)
    assert host.dev.stats.ignored_requests == 1


def test_installation_mode_password_and_config_write():
    host = booted(initial_baud=500000)
    # 77h outside installation mode is refused with 92h.
    block = m.ConfigBlock(units=0, measuring_mode=6, availability=0x02)
    assert host.ask(m.WriteConfig(block))[1:] == H("02 80 02 00 92 10 7F 33")
    # A wrong password: A0 01, mode unchanged.
    out = host.ask(m.SwitchMode.installation(b"WRONG_PW"))
    assert m.parse_reply(telegrams(TelegramDecoder().feed(out))[0]) == m.ModeSwitched(False)
    assert host.dev.mode == 0x25
    out = host.ask(m.SwitchMode.test_password())
    assert m.parse_reply(telegrams(TelegramDecoder().feed(out))[0]) == m.ModeSwitched(True)
    assert host.dev.mode == 0x25
    out = host.ask(m.SwitchMode.installation())
    assert out == b"\x06" + H("02 80 03 00 A0 00 10 16 0A")
    assert host.dev.mode == 0x00
    out = host.ask(m.WriteConfig(block))
    reply = m.parse_reply(telegrams(TelegramDecoder().feed(out))[0])
    assert reply == m.ConfigWritten(True, block)
    assert host.dev.units is Units.CM and host.dev.measuring_mode is MeasuringMode.FIELD_A_32M
    assert host.dev.realtime_indices
    out = host.ask(m.ReadConfig())
    assert m.parse_reply(telegrams(TelegramDecoder().feed(out))[0]) == m.ConfigReply(block)
    # B0 now says cm and carries the two counters.
    host.ask(m.SwitchMode.on_request())
    (b0,) = telegrams(TelegramDecoder().feed(host.ask(m.RequestScan(), 0.2)), 0xB0)
    values = m.parse_reply(b0)
    assert values.units is Units.CM and values.scan_counter is not None
    assert len(b0.data) == 2 + 2 * 361 + 2


def test_config_write_with_invalid_values_is_rejected():
    host = booted()
    host.ask(m.SwitchMode.installation())
    bad = m.ConfigBlock(units=1, measuring_mode=0x07)
    reply = m.parse_reply(telegrams(TelegramDecoder().feed(host.ask(m.WriteConfig(bad))))[0])
    assert reply.ok is False and reply.config == m.ConfigBlock(units=1)


@pytest.mark.parametrize("variant, n", [((180, 100), 181), ((180, 50), 361), ((100, 100), 101),
                                        ((100, 50), 201), ((100, 25), 401)])
def test_variant_switch_and_single_scan(variant, n):
    host = booted(initial_baud=500000)
    out = host.ask(m.SetVariant(*variant))
    assert m.parse_reply(telegrams(TelegramDecoder().feed(out))[0]) == m.VariantReply(True, *variant)
    assert host.dev.variant == Variant(*variant)
    host.send(m.RequestScan())
    t_req = host.t
    events = host.events(0.2)
    (b0,) = telegrams(events, 0xB0)
    assert len(b0.encode()) == 10 + 2 * n
    assert isinstance(events[0], Ack)
    # answered within 60 ms (plus its wire time)
    assert host.log[-1][0] - t_req < 0.06 + (10 + 2 * n) / 50000 + 0.002


def test_invalid_variant_is_refused_and_the_old_one_kept():
    host = booted()
    out = host.ask(m.SetVariant(180, 25))
    assert m.parse_reply(telegrams(TelegramDecoder().feed(out))[0]) == m.VariantReply(False, 180, 50)
    assert host.dev.variant == Variant(180, 50)


def test_single_scan_refused_while_streaming():
    host = booted(initial_baud=500000)
    host.ask(m.SwitchMode.stream_all(), 0.05)
    out = host.ask(m.RequestScan(), 0.005)
    assert H("02 80 02 00 92 10 7F 33") in out


# --------------------------------------------------------------------- baud

def test_baud_switch_answered_at_old_rate_then_new_rate_works():
    host = booted()
    host.baud = 9600
    host.send(m.SwitchMode.baud(38400))
    t_sent = host.t
    out = host.run(0.2)
    assert out == b"\x06" + H("02 80 03 00 A0 00 10 16 0A")
    # The 10 bytes went out at 9600: about 10.4 ms from first to last byte.
    times = [t for t, _ in host.log]
    assert times[-1] - t_sent >= 0.01 + 10 / 960 - 0.002
    assert host.dev.baud == 38400
    # The host still at 9600 gets garbage and is not understood.
    host.log.clear()
    out = host.ask(m.RequestStatus(), 0.3)
    assert out == b"" and host.dev.stats.garbled_in > 0
    host.baud = 38400
    out = host.ask(m.RequestStatus(), 0.3)
    assert out[:6] == H("06 02 80 9A 00 B1")
    host.baud = 9600
    out = host.ask(m.RequestStatus(), 0.3)
    assert out == b""


def test_garbled_output_while_rates_differ():
    host = booted(initial_baud=38400)
    host.ask(m.SwitchMode.stream_all(), 0.05)
    host.baud = 9600
    out = host.run(1.0)
    assert len(out) > 100
    assert telegrams(TelegramDecoder().feed(out)) == []
    assert not set(out) & {0x02, 0x06, 0x15}
    assert host.dev.stats.garbled_out > 0


def test_garble_scales_with_the_rate_ratio():
    rng = np.random.default_rng(0)
    data = bytes(range(256)) * 40
    assert len(garble(data, 500000, 9600, rng)) == pytest.approx(len(data) * 9600 / 500000, abs=2)
    assert len(garble(data, 9600, 38400, rng)) == 2 * len(data)
    assert len(garble(data, 19200, 9600, rng)) == pytest.approx(len(data) / 2, abs=1)


# ---------------------------------------------------------------- streaming

def stream(baud: int, variant, seconds: float, interlaced: bool = False) -> list:
    host = booted(initial_baud=baud, variant=variant)
    host.ask(m.SwitchMode.interlaced() if interlaced else m.SwitchMode.stream_all(), 0.05)
    host.run(seconds)
    return list(host.dev.history)


def wire_bound_losses(baud: int, n_bytes: int, revolutions: int) -> int:
    """Scans lost between two streamed ones when the next scan complete after the
    telegram has left goes out: its wire time rounded up to whole scans, less one."""
    return math.ceil(n_bytes * 10 / baud / (revolutions * 0.01332)) - 1


# Scans lost between two transmitted scans, by rate and variant (0.25 deg is the
# 100 deg field; "interlaced" one partial per revolution): the wire-time bound of
# the protocol sheet, which the real LMS200 reaches at 38400 (213 ms, 7 lost at
# 180/0.5; [TL] table 10-17's "best case" says 8). Telegram sizes in bytes: 180/1
# 372, 180/0.5 732, 100/0.25 812, interlaced partials 372 (x.00) / 370.
@pytest.mark.parametrize("baud, variant, interlaced, lost", [
    (9600, (100, 25), False, 15), (9600, (180, 50), False, 28), (9600, (180, 100), False, 29),
    (19200, (100, 25), False, 7), (19200, (180, 50), False, 14), (19200, (180, 100), False, 14),
    (19200, (180, 50), True, 14),
    (38400, (100, 25), False, 3), (38400, (180, 50), False, 7), (38400, (180, 100), False, 7),
    (38400, (180, 50), True, 7),
    (500000, (100, 25), False, 0), (500000, (180, 50), False, 0), (500000, (180, 100), False, 0),
    (500000, (180, 50), True, 0),
])
def test_scans_lost_between_transmitted_scans_are_the_wire_time_bound(baud, variant,
                                                                      interlaced, lost):
    history = stream(baud, variant, 2.0 if baud == 500000 else 6.0, interlaced)
    revs = 1 if interlaced else {100: 1, 50: 2, 25: 4}[variant[1]]
    n_bytes = 2 * len(history[0].values) + 10
    if not interlaced:
        assert wire_bound_losses(baud, n_bytes, revs) == lost
    gaps = {((b.scan_counter - a.scan_counter) % 256) // revs - 1
            for a, b in zip(history, history[1:], strict=False)}
    assert len(history) >= 3 and gaps == {lost}


@pytest.mark.parametrize("baud, variant, rate", [
    (500000, (180, 100), 75.0),         # every scan
    (500000, (180, 50), 37.5),          # two revolutions per scan
    (500000, (100, 25), 18.75),         # four
    (38400, (180, 50), 75 / 2 / 8),     # 4.69 Hz: every 8th scan, as the real LMS200
    (38400, (180, 100), 75 / 8),        # 9.4 Hz
    (19200, (180, 50), 75 / 2 / 15),    # 2.5 Hz
    (9600, (180, 50), 75 / 2 / 29),     # 1.29 Hz
])
def test_streaming_rate(baud, variant, rate):
    history = stream(baud, variant, 2.0 if baud == 500000 else 6.0)
    periods = np.diff([s.t_end for s in history])
    assert 1 / np.median(periods) == pytest.approx(rate, rel=0.01)
    assert np.all(periods >= len(history[0].values) * 2 * 10 / baud)  # never faster than the wire


def real_streaming_periods(path) -> np.ndarray:
    """Seconds between the B0 telegrams a host received from the real LMS200."""
    from service.recordings import HostLogRecords
    times = [t for t, telegram in HostLogRecords(str(path)) if telegram[4] == 0xB0]
    return np.diff(times)


def test_streaming_period_at_38400_is_the_real_lms200s(shared_data):
    """The real unit's B0 telegrams at 38400 Bd, 180/0.5 arrive every 213 ms (its
    host's receive times); the model's period, on its own clock, within 2 % of that."""
    log = shared_data / "lms200-real-38400.log.xz"
    if not log.exists():
        pytest.skip(f"{log} not present")
    real = real_streaming_periods(log)
    assert len(real) == 226
    real_period = float(np.median(real))
    assert real_period == pytest.approx(0.2133, abs=0.001)
    assert float(np.std(real)) < 0.004
    history = stream(38400, (180, 50), 6.0)
    model = float(np.median(np.diff([s.t_end for s in history])))
    assert model == pytest.approx(real_period, rel=0.02)
    assert model != pytest.approx(0.2398, rel=0.02)  # the old "free when it began" rule


def test_streaming_skips_scans_at_low_rates():
    host = booted(initial_baud=38400)
    host.ask(m.SwitchMode.stream_all(), 0.1)
    host.run(3.0)
    st = host.dev.stats
    assert st.scans_skipped > 5 * st.scans_sent


@pytest.mark.parametrize("resolution, partials", [(50, [0, 2]), (25, [0, 1, 2, 3]), (100, [0])])
def test_interlaced_partials(resolution, partials):
    host = booted(initial_baud=500000, variant=(180 if resolution != 25 else 100, resolution))
    host.ask(m.SwitchMode.interlaced(), 0.05)
    events = host.events(0.5)
    scans = [m.parse_reply(t) for t in telegrams(events, 0xB0)]
    assert len(scans) == pytest.approx(0.5 * 75, abs=3)  # one partial per revolution
    seq = [s.partial for s in scans]
    assert all(s.interlaced for s in scans)
    assert set(seq) == set(partials)
    for a, b in zip(seq, seq[1:], strict=False):
        assert partials.index(b) == (partials.index(a) + 1) % len(partials)
    assert all(len(s.values) == (181 if s.partial == 0 else 180) for s in scans)
    assert all(t.data[1] & 0x20 for t in telegrams(events, 0xB0))


def test_variant_change_stops_streaming():
    host = booted(initial_baud=500000)
    host.ask(m.SwitchMode.stream_all(), 0.1)
    host.ask(m.SetVariant(180, 100), 0.01)
    assert host.dev.mode == 0x25
    assert telegrams(TelegramDecoder().feed(host.run(0.3)), 0xB0) == []


def test_request_mid_telegram_truncates_it():
    host = booted()
    host.ask(m.SwitchMode.stream_all(), 0.05)
    dec = TelegramDecoder()
    dec.feed(host.run(0.4))  # mid-way through the first 762 ms telegram
    host.send(m.SwitchMode.on_request())
    events = dec.feed(host.run(0.1)) + dec.expire()
    assert [type(e) for e in events] == [CorruptTelegram, Ack, Telegram] or \
        [type(e) for e in events][-2:] == [Ack, Telegram]
    assert telegrams(events)[-1].command == 0xA0
    (sent,) = host.dev.history
    assert not sent.intact and "truncated" in sent.faults
    assert host.dev.stats.truncated == 1
    assert host.run(1.0) == b""  # streaming stopped


def test_streamed_values_are_the_history_and_the_world():
    noise = NoiseModel(sigma=0.0, spurious_fraction=0.0)
    host = booted(initial_baud=500000, noise=noise, units="mm", measuring_mode=6)
    host.send(m.SwitchMode.stream_all())
    b0s = telegrams(host.events(0.5), 0xB0)
    history = list(host.dev.history)
    assert len(b0s) == len(history) >= 15
    world = paper_world()
    for tel, sent in zip(b0s, history, strict=True):
        values = m.parse_reply(tel)
        assert np.array_equal(values.values, sent.values)
        scan = decode_scan(values, sent.config)
        np.testing.assert_array_equal(scan.ranges, sent.ranges)
        truth, _ = raycast(world, sent.pose, scan.angles)
        ok = np.isfinite(truth) & (truth < 32.0)
        np.testing.assert_allclose(scan.ranges[ok], truth[ok], atol=0.0006)
        assert sent.intact
    poses = np.array([s.pose for s in history])
    assert np.all(np.diff(poses[:, 0]) >= 0) and poses[-1, 0] > poses[0, 0]  # A to B: eastwards
    travelled = np.hypot(*(poses[-1, :2] - poses[0, :2]))
    assert travelled == pytest.approx(0.5 * (history[-1].t_end - history[0].t_end), rel=0.05)


# --------------------------------------------------------------- reset, power

def test_reset_returns_to_9600_and_sends_91h_then_90h():
    host = booted(initial_baud=38400, boot_delay=0.0)
    host.baud = 38400
    out = host.ask(m.Reset(), 0.012)
    assert out == b"\x06" + H("02 80 02 00 91 10 79 30")
    assert host.dev.baud == 9600
    host.baud = 9600
    (t90,) = telegrams(host.events(0.2))
    assert t90.command == 0x90


def test_power_cycle_resets_mode_rate_and_variant_but_keeps_config():
    host = booted(initial_baud=500000)
    host.ask(m.SwitchMode.installation(), 0.05)
    host.ask(m.WriteConfig(m.ConfigBlock(units=0)), 0.05)
    host.ask(m.SetVariant(100, 100), 0.05)
    host.ask(m.SwitchMode.stream_all(), 0.05)
    host.dev.power_cycle(host.t, boot_delay=0.1)
    assert host.dev.baud == 9600 and host.dev.mode == 0x25 and host.dev.variant == Variant(180, 50)
    assert host.dev.units is Units.CM
    assert host.run(0.099) == b""
    assert host.run(0.05).startswith(H("02 80 17 00 90"))


def test_permanent_baud_survives_power_cycle():
    host = booted(initial_baud=38400)
    host.ask(m.SwitchMode.installation())
    out = host.ask(m.SetPermanentBaud(1))
    assert m.parse_reply(telegrams(TelegramDecoder().feed(out))[0]) == m.PermanentBaudReply(True)
    host.dev.power_cycle(host.t, boot_delay=0.0)
    assert host.dev.baud == 38400


# -------------------------------------------------------------------- faults

def streaming(faults: Faults, seconds: float = 1.0, **settings):
    """Stream at 500 kBd with ``faults``; (host, decoder, events) of everything received.
    The telegram on the line at the end is still pending in the decoder."""
    host = booted(initial_baud=500000, **settings)
    host.dev.set_faults(faults)
    dec = TelegramDecoder()
    host.send(m.SwitchMode.stream_all())
    events = dec.feed(host.run(seconds))
    return host, dec, events


def test_fault_bit_flips():
    host, dec, events = streaming(Faults(bit_flip_rate=2e-4))
    hist = list(host.dev.history)
    assert host.dev.stats.flipped_bits > 0 and dec.stats.crc_errors > 0
    bad = [s for s in hist if not s.intact]
    assert bad and all("bit_flip" in s.faults for s in bad)
    # Every intact telegram arrives intact.
    got = {m.parse_reply(t).values.tobytes() for t in telegrams(events, 0xB0)}
    assert {s.values.tobytes() for s in hist if s.intact} <= got


def test_fault_dropped_bytes():
    host, dec, events = streaming(Faults(drop_rate=2e-4))
    assert host.dev.stats.dropped_bytes > 0 and dec.stats.errors > 0
    assert any("drop" in s.faults for s in host.dev.history)


def test_fault_false_headers_do_not_lose_telegrams():
    host, dec, events = streaming(Faults(false_header_rate=1.0))
    hist = list(host.dev.history)  # complete telegrams; one more may be on the line
    assert host.dev.stats.false_headers in (len(hist), len(hist) + 1)
    assert len(hist) > 20
    assert all(s.intact and "false_header" in s.faults for s in hist)
    # The last complete one is held back until the line goes idle (the false
    # header's claimed length reaches past it).
    events += dec.expire()
    assert dec.stats.resyncs >= len(hist)
    assert len(telegrams(events, 0xB0)) == len(hist)
    # sicktoolbox-style framing (no backtracking) would lose them: the false header
    # claims the real telegram's length.
    raw = host.run(0.1)
    i = raw.find(b"\x02\x80")
    assert raw[i + 2] | raw[i + 3] << 8 == 2 * 361 + 4 and raw[i + 4] == 0xB0


def test_fault_stall_pauses_mid_telegram():
    host, dec, events = streaming(Faults(stall_rate=1.0, stall_seconds=0.05), seconds=0.6)
    times = [t for t, _ in host.log]
    assert max(np.diff(times)) >= 0.05
    assert host.dev.stats.stalls > 0
    assert all("stall" in s.faults and not s.intact for s in host.dev.history)


def test_fault_nak_storm():
    host = booted()
    host.dev.set_faults(Faults(nak_storm=3))
    for _ in range(3):
        assert host.ask(m.RequestStatus(), 0.1) == b"\x15"
    assert host.ask(m.RequestStatus(), 0.3)[:2] == b"\x06\x02"


def test_no_faults_means_every_scan_intact():
    host, dec, events = streaming(Faults(), seconds=1.0)
    assert dec.stats.errors == 0
    assert all(s.intact for s in host.dev.history)
    assert len(telegrams(events, 0xB0)) == len(host.dev.history)


def test_settings_validation_names_the_value():
    with pytest.raises(ValueError, match="initial baud must be one of 9600, 19200, 38400, 500000"):
        DeviceSettings(initial_baud=115200)
    with pytest.raises(ValueError, match="variant must be one of"):
        DeviceSettings(variant=(180, 25))
    with pytest.raises(ValueError, match="drop_rate must be a probability"):
        Faults(drop_rate=1.5)


def test_nak_is_the_only_answer_even_while_streaming():
    host, dec, _ = streaming(Faults(), seconds=0.1)
    bad = bytearray(m.RequestStatus().encode())
    bad[-2] ^= 1
    host.send(bytes(bad))
    events = dec.feed(host.run(0.015)) + dec.expire()
    assert any(isinstance(e, Nak) for e in events)
    assert not any(isinstance(e, Ack) for e in events)
    assert math.isfinite(host.dev.next_deadline())


def test_single_partial_scan_on_request_and_status_follows_config():
    host = booted(initial_baud=500000, variant=(100, 25))
    partials = []
    for _ in range(4):
        (b0,) = telegrams(TelegramDecoder().feed(host.ask(m.RequestScan(8), 0.06)), 0xB0)
        values = m.parse_reply(b0)
        assert values.interlaced and len(values.values) == (181 if values.partial == 0 else 180)
        partials.append(values.partial)
    assert set(partials) <= {0, 1, 2, 3} and len(set(partials)) > 1
    host.ask(m.SwitchMode.installation())
    host.ask(m.WriteConfig(m.ConfigBlock(units=0, measuring_mode=3)))
    host.ask(m.SwitchMode.stream_all())
    (tel,) = telegrams(TelegramDecoder().feed(host.ask(m.RequestStatus(), 0.01)), 0xB1)
    status = m.parse_reply(tel)
    assert (status.units, status.measuring_mode, status.operating_mode) == (0, 3, 0x24)
    assert status.baud == 500000 and status.variant == Variant(100, 25)


def test_a_caller_held_up_mid_telegram_marks_it_late():
    # The emulator's thread was late (a loaded host): the telegram half way out reaches
    # the host with a pause the real device never makes, so a driver may lose it.
    host = booted(initial_baud=38400)
    host.send(m.SwitchMode.stream_all())
    host.run(0.2)
    n = len(host.dev.history)
    while len(host.dev.history) == n or not host.dev._tx or host.dev._tx[0].sent == 0:
        host.run(0.002)  # until a scan telegram is part way out
    host.dev.mark_late()
    late = host.dev._tx[0]
    host.run(0.3)
    entry = next(e for e in host.dev.history if e.index == late.scan["index"])
    assert "late" in entry.faults and entry.intact  # its bytes are right, its timing is not
    others = [e for e in host.dev.history if e.index != entry.index and "truncated" not in e.faults]
    assert others and all(e.intact and "late" not in e.faults for e in others)
    host.dev.mark_late()  # nothing half way out: no effect


ACK_BYTE = b"\x06"


def stop_while_a_scan_is_on_the_line(request_in_flight: str):
    """Stream at 38400 180/0.5, send 20h 25h 50 ms into a scan telegram; (host, the
    request's time, the bytes after it, their decoded events)."""
    host = booted(initial_baud=38400, request_in_flight=request_in_flight)
    host.ask(m.SwitchMode.stream_all(), 0.05)
    seen = b""
    while b"\x02\x80\xd6\x02\xb0" not in seen:
        seen += host.run(0.001)
    host.run(0.05)
    t_request = host.t
    host.send(m.SwitchMode.on_request())
    n_before = len(host.log)
    events = host.events(0.6)
    return host, t_request, host.log[n_before:], events


def test_a_stop_while_streaming_lets_the_scan_in_flight_finish_when_so_set():
    host, t_request, log, events = stop_while_a_scan_is_on_the_line("finish")
    scan = host.dev.history[-1]
    assert scan.intact and "truncated" not in scan.faults
    wire = 732 * 10 / 38400
    ack_time = next(t for t, chunk in log if ACK_BYTE in chunk)
    assert scan.t_end < ack_time <= scan.t_end + 0.003  # ack_delay, one byte, a 1 ms step
    assert wire - 0.05 <= ack_time - t_request <= wire - 0.05 + 0.004
    kinds = [e.command if isinstance(e, Telegram) else type(e).__name__ for e in events]
    assert kinds[-2:] == ["Ack", 0xA0]  # the rest of the scan went out first
    assert host.dev.mode == m.OperatingMode.ON_REQUEST


def test_a_stop_while_streaming_cuts_the_scan_in_flight_by_default():
    host, t_request, log, events = stop_while_a_scan_is_on_the_line("cut")
    scan = host.dev.history[-1]
    assert "truncated" in scan.faults
    ack_time = next(t for t, chunk in log if ACK_BYTE in chunk)
    assert ack_time - t_request <= 0.003
    assert [e for e in events if isinstance(e, Telegram)][-1].command == 0xA0


def test_the_real_lms200_answered_a_stop_before_its_scan_in_flight_would_have_ended(shared_data):
    """The one real trace of a request while streaming (38400, 180/0.5): the 20h 25h
    goes out 35 ms after a B0 ended, so the next B0 (every 213 ms, 190.6 ms on the
    wire) is on the line; the A0 comes 109 ms after the request, before the 178 ms
    that scan had left: the device did not finish it first (so "cut" is the default)."""
    import lzma
    import re
    from datetime import UTC, datetime

    from service.recordings import HostLogRecords
    log = shared_data / "lms200-real-38400.log.xz"
    if not log.exists():
        pytest.skip(f"{log} not present")
    with lzma.open(log, "rt") as fh:
        stop_line = next(ln for ln in fh if "MONITOR_REQUEST_VALUES" in ln)
    text = re.search(r"\] (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}):", stop_line).group(1)
    t_request = datetime.strptime(text, "%Y-%m-%d %H:%M:%S,%f").replace(tzinfo=UTC).timestamp()
    records = list(HostLogRecords(str(log)))
    b0 = [t for t, telegram in records if telegram[4] == 0xB0 and t < t_request]
    t_reply = next(t for t, telegram in records if t > t_request)
    period = float(np.median(np.diff(b0)))
    in_flight_end = b0[-1] + period
    assert in_flight_end - 732 * 10 / 38400 < t_request  # the next scan had started
    assert t_reply - t_request == pytest.approx(0.109, abs=0.002)
    assert in_flight_end - t_request == pytest.approx(0.178, abs=0.003)
    assert t_reply < in_flight_end - 0.05
    assert DeviceSettings().request_in_flight == "cut"
