"""The streaming telegram decoder on real recordings, crafted faults and
hypothesis-generated chunkings and garbage."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from driver.framing import (
    ACK,
    FRAME_OVERHEAD,
    MAX_LENGTH,
    Ack,
    CorruptTelegram,
    Telegram,
    TelegramDecoder,
    encode_reply,
    sick_crc16,
    sick_crc16_reference,
)

pytestmark = pytest.mark.timeout(120)

STREAM = "lms200-real-38400.bin"
SCAN = "lms2xx-b0-361-mm.bin"


@pytest.fixture(scope="module")
def stream(shared_data) -> bytes:
    return (shared_data / STREAM).read_bytes()


@pytest.fixture(scope="module")
def stream_telegrams(stream) -> list[Telegram]:
    dec = TelegramDecoder()
    events = dec.feed(stream)
    assert all(isinstance(e, Telegram) for e in events)
    return events


def telegrams(events) -> list[Telegram]:
    return [e for e in events if isinstance(e, Telegram)]


def decode_all(chunks, **kwargs) -> tuple[list, TelegramDecoder]:
    dec = TelegramDecoder(**kwargs)
    events = []
    for c in chunks:
        events += dec.feed(c)
    events += dec.expire()
    return events, dec


def is_subsequence(needles, haystack) -> bool:
    it = iter(haystack)
    return all(any(n == h for h in it) for n in needles)


# ------------------------------------------------------------- real recordings

def test_real_stream_decodes_completely(stream, stream_telegrams):
    dec = TelegramDecoder()
    events = dec.feed(stream)
    assert len(events) == 238
    codes = [t.command for t in events]
    assert codes.count(0xB0) == 227
    assert sorted(set(codes)) == [0xA0, 0xB0, 0xB1, 0xB2, 0xBA, 0xF4, 0xF7]
    assert codes.count(0xA0) == 5 and codes.count(0xB1) == 2
    assert dec.stats.telegrams == 238
    assert dec.stats.errors == 0 and dec.stats.resyncs == 0
    assert dec.stats.bytes_discarded == 0 and dec.pending == 0
    assert all(t.status == 0x11 and t.address == 0x80 for t in events)
    # The decoder's offsets tile the stream exactly.
    assert events[-1].end == len(stream)
    starts = [0] + [t.end for t in events[:-1]]
    assert all(stream[s:t.end] == t.encode() for s, t in zip(starts, events, strict=True))
    assert all(len(t.data) == 724 for t in events if t.command == 0xB0)


def test_real_scan_telegram(shared_data):
    raw = (shared_data / SCAN).read_bytes()
    assert len(raw) == 732
    (t,) = TelegramDecoder().feed(raw)
    assert (t.address, t.command, t.status, len(t.data)) == (0x80, 0xB0, 0x10, 724)
    assert t.encode() == raw
    assert sick_crc16(raw[:-2]) == 0x4764 == sick_crc16_reference(raw[:-2])


def test_false_headers_occur_inside_real_payloads(stream_telegrams):
    # Why backtracking matters: "02 80" appears inside real scans' data.
    inside = sum(b"\x02\x80" in t.encode()[2:] for t in stream_telegrams)
    assert inside >= 10


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start=st.integers(0, 166_000))
def test_joining_mid_stream_loses_only_the_cut_telegram(stream, stream_telegrams, start):
    start = min(start, len(stream) - 1)
    events, dec = decode_all([stream[start:]])
    expected = [t for t in stream_telegrams if t.end - len(t) >= start]
    assert telegrams(events) == expected
    assert [t.end for t in telegrams(events)] == [t.end - start for t in expected]


# ------------------------------------------------------------------ properties

@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_any_chunking_gives_the_same_telegrams(stream, stream_telegrams, data):
    # A window of the stream, cut at random points (including 1-byte chunks).
    lo = data.draw(st.integers(0, len(stream_telegrams) - 12))
    window = stream_telegrams[lo:lo + 12]
    blob = b"".join(t.encode() for t in window)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(blob)), max_size=40)))
    chunks = [blob[a:b] for a, b in zip([0, *cuts], [*cuts, len(blob)], strict=True)]
    events, dec = decode_all(chunks)
    assert events == window
    ends = [sum(len(t) for t in window[:k + 1]) for k in range(len(window))]
    assert [e.end for e in events] == ends
    assert dec.stats.errors == 0


def false_header(address: int = 0x80,
                 codes=(0xB0, 0xA0, 0xB1, 0x90, 0xF7)) -> st.SearchStrategy[bytes]:
    """``02 80 <plausible length> <a real response code> ...``: a fake frame start."""
    return st.builds(
        lambda n, code, tail: bytes((0x02, address, n & 0xFF, n >> 8, code)) + tail,
        st.integers(1, MAX_LENGTH), st.sampled_from(codes), st.binary(max_size=24))


def garbage_strategy(address: int = 0x80, codes=(0xB0, 0xA0, 0xB1, 0x90, 0xF7)):
    return st.one_of(
        st.binary(max_size=64),
        false_header(address, codes),
        st.lists(st.sampled_from([0x02, address, 0x06, 0x15, *codes, 0xD6, 0x00, 0x69, 0x41]),
                 max_size=40).map(bytes),
    )


garbage = garbage_strategy()
request_garbage = garbage_strategy(0x00, (0x20, 0x30, 0x31, 0x3B, 0x77))


def build_with_garbage(data, picks: list[Telegram], junk_strategy=garbage):
    """picks interleaved with garbage; some telegrams get an ACK byte right before
    them. Returns the bytes and, per telegram, (telegram, true end offset, acked)."""
    n = len(picks) + 1
    junk = data.draw(st.lists(junk_strategy, min_size=n, max_size=n))
    acked = data.draw(st.lists(st.booleans(), min_size=len(picks), max_size=len(picks)))
    blob, truth = b"", []
    for j, t, ack in zip(junk, picks, acked, strict=False):
        blob += j + (b"\x06" if ack else b"") + t.encode()
        truth.append((t, len(blob), ack))
    return blob + junk[-1], truth


def find_in_order(truth, events) -> None:
    """Every real telegram is among the events, in order, at its true offset, with
    an Ack right before it if an ACK byte preceded it."""
    k = 0
    for t, end, ack in truth:
        while not (isinstance(events[k], Telegram) and events[k] == t and events[k].end == end):
            k += 1  # IndexError here means a real telegram was lost
        if ack:
            assert isinstance(events[k - 1], Ack) and events[k - 1].end == end - len(t)
        k += 1


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_garbage_between_telegrams_never_loses_a_telegram(stream_telegrams, data):
    picks = data.draw(st.lists(st.sampled_from(stream_telegrams), min_size=1, max_size=6))
    # Short replies make the garbage's false lengths span several real telegrams.
    picks += [Telegram(0x80, 0xA0, b"\x00", 0x10), Telegram(0x80, 0x92, b"", 0x10)]
    picks = data.draw(st.permutations(picks))
    blob, truth = build_with_garbage(data, picks)
    chunk = data.draw(st.integers(1, 2000))
    events, dec = decode_all([blob[i:i + chunk] for i in range(0, len(blob), chunk)])
    # Garbage may by chance hold a valid telegram; every real one must be there, in order.
    find_in_order(truth, events)
    assert dec.pending == 0


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_garbage_between_requests_never_loses_a_request(data):
    # The emulator's side: host-to-device requests, no status byte, any address.
    requests = [Telegram(0, 0x20, b"\x24"), Telegram(0, 0x31), Telegram(0, 0x3B, b"\xb4\x00\x32\x00"),
                Telegram(5, 0x30, b"\x01"), Telegram(0, 0x77, bytes(range(34)))]
    picks = data.draw(st.lists(st.sampled_from(requests), min_size=1, max_size=8))
    blob, truth = build_with_garbage(data, picks, request_garbage)
    chunk = data.draw(st.integers(1, 300))
    events, _ = decode_all([blob[i:i + chunk] for i in range(0, len(blob), chunk)],
                           from_device=False)
    find_in_order(truth, events)


@settings(max_examples=150, deadline=None)
@given(chunks=st.lists(st.one_of(st.binary(max_size=900), false_header()), max_size=12),
       from_device=st.booleans())
def test_arbitrary_bytes_never_raise_and_stay_bounded(chunks, from_device):
    dec = TelegramDecoder(from_device=from_device, address=None if from_device else 0)
    for c in chunks:
        dec.feed(c)
        # Only a frame that may still complete is held back: less than one maximal telegram.
        assert dec.pending < MAX_LENGTH + FRAME_OVERHEAD
    dec.expire()
    assert dec.pending == 0
    assert dec.offset == sum(map(len, chunks))


REPLIES = [
    Telegram(0x80, 0xA0, b"\x00", 0x10),
    Telegram(0x80, 0xB2, b"", 0x10),
    Telegram(0x80, 0xBB, bytes.fromhex("01b4003200"), 0x10),
]


@settings(max_examples=80, deadline=None)
@given(cut=st.integers(1, 700), reply=st.sampled_from(REPLIES), idle_first=st.booleans())
def test_expire_after_truncated_telegram_yields_the_following_reply(shared_data, cut, reply,
                                                                     idle_first):
    scan = (shared_data / SCAN).read_bytes()
    assert scan[4] == 0xB0
    dec = TelegramDecoder()
    events = dec.feed(scan[:cut])
    if idle_first:  # the line went idle after the cut, before the ACK arrived
        events += dec.expire()
    events += dec.feed(bytes((ACK,)) + reply.encode())
    events += dec.expire()
    assert telegrams(events)[-1] == reply
    assert reply not in telegrams(events)[:-1]
    i = events.index(reply)
    assert isinstance(events[i - 1], Ack)
    rejected = [e.reason for e in events[:i] if isinstance(e, CorruptTelegram)]
    if cut >= 5:  # a full header: the frame waited for its bytes until the line went idle
        assert rejected == ["truncated"]
    elif cut >= 2:  # "02 80" then the ACK read as part of the header
        assert len(rejected) == 1
    assert dec.pending == 0


# -------------------------------------------------------------------- counters

def test_crc_error_is_counted_and_the_next_telegram_kept():
    a = bytearray(encode_reply(0xBB, bytes.fromhex("01b4003200")))
    a[6] ^= 0x01
    b = encode_reply(0xA0, b"\x00")
    dec = TelegramDecoder()
    events = dec.feed(bytes(a) + b)
    assert telegrams(events) == [Telegram(0x80, 0xA0, b"\x00", 0x10)]
    (bad,) = [e for e in events if isinstance(e, CorruptTelegram)]
    assert (bad.reason, bad.command, bad.length, bad.end) == ("crc", 0xBB, 7, len(a))
    assert (dec.stats.crc_errors, dec.stats.resyncs, dec.stats.length_errors) == (1, 1, 0)


def test_implausible_length_is_counted():
    b = encode_reply(0xA0, b"\x00")
    dec = TelegramDecoder()
    # 813 > the device's 812-byte buffer; 0 and 1 are below a reply's minimum.
    junk = bytes.fromhex("02802d03b0") + bytes.fromhex("02800000b0") + bytes.fromhex("02800100b0")
    events = dec.feed(junk + b)
    assert telegrams(events) == [Telegram(0x80, 0xA0, b"\x00", 0x10)]
    assert dec.stats.length_errors == 3 and dec.stats.resyncs == 3
    assert dec.stats.crc_errors == 0


def test_false_header_with_plausible_length_does_not_swallow_the_next_telegram():
    # sicktoolbox loses every scan to this prefix (protocol sheet section 5).
    real = encode_reply(0xB0, bytes.fromhex("6941") + bytes(722))
    dec = TelegramDecoder()
    events = dec.feed((bytes.fromhex("02801000b0ad") + real) * 3)
    assert len(telegrams(events)) == 3
    assert dec.stats.crc_errors == 3 and dec.stats.resyncs == 3


def test_unknown_response_code_is_counted():
    b = encode_reply(0xA0, b"\x00")
    dec = TelegramDecoder()
    events = dec.feed(bytes.fromhex("0280050033") + b)
    assert telegrams(events) == [Telegram(0x80, 0xA0, b"\x00", 0x10)]
    assert dec.stats.code_errors == 1


def test_other_device_address_is_skipped_not_counted():
    other = encode_reply(0xA0, b"\x00", address=3)
    mine = encode_reply(0xA0, b"\x01")
    dec = TelegramDecoder(address=0)
    assert telegrams(dec.feed(other + mine)) == [Telegram(0x80, 0xA0, b"\x01", 0x10)]
    assert dec.stats.errors == 0
    assert telegrams(TelegramDecoder(address=None).feed(other))[0].address == 0x83


def test_ack_and_nak_bytes_are_reported():
    dec = TelegramDecoder()
    events = dec.feed(b"\x06" + encode_reply(0xA0, b"\x00") + b"\x15")
    assert [type(e).__name__ for e in events] == ["Ack", "Telegram", "Nak"]
    assert (dec.stats.acks, dec.stats.naks) == (1, 1)


def test_request_decoding_for_the_emulator():
    req = Telegram(0x00, 0x20, b"\x24").encode()
    dec = TelegramDecoder(from_device=False)
    (t,) = dec.feed(req)
    assert (t.address, t.command, t.data, t.status) == (0, 0x20, b"\x24", None)
    # A reply code is not a request.
    assert dec.feed(encode_reply(0xA0, b"\x00")) == []


@given(data=st.binary(max_size=900))
@settings(max_examples=200, deadline=None)
def test_fast_crc_equals_reference(data):
    assert sick_crc16(data) == sick_crc16_reference(data)
