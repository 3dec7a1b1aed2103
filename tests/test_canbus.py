"""The bus timing model: bit-exact frame lengths, arbitration, delivery, fault confinement, statistics."""
from __future__ import annotations

import random

import can
import pytest
from hypothesis import given, settings, strategies as st

from hil_sim.canbus import ErrorState, FrameRule, NodeConfig, TimedBus
from hil_sim.canframe import crc15, fd_length, frame_bits, frame_time_s

M = can.Message


# ---------------------------------------------------------------- hand-worked frame lengths
def test_crc15_has_the_catalogue_check_value():
    # CRC-15/CAN (poly 0x4599, init 0, no reflection): check value 0x059E for "123456789"
    assert crc15(int.from_bytes(b"123456789", "big"), 72) == 0x059E


def test_classic_id0_no_data_is_53_bits():
    # SOF, 11 ID, RTR, IDE, r0, DLC 0000: 19 zeros; the CRC-15 of all-zero bits is 0: 15 more zeros.
    # 34 zeros get a stuff bit after every fifth: after zeros 5, 10, 15, 20, 25, 30 -> 6 stuff bits.
    # 34 + 6 + CRC delimiter + ACK slot + ACK delimiter + 7 EOF + 3 intermission = 53
    assert frame_bits(M(arbitration_id=0, is_extended_id=False, data=b"")) == (53, 0)


def test_classic_0x555_with_one_byte_0x55_is_57_bits():
    # 0 10101010101 | RTR IDE r0 = 000 | DLC 0001 | data 01010101 | CRC 111100010010111 (CRC-15 of the
    # 27 bits before it, checked by the catalogue test above)
    # runs: RTR..DLC2 are five zeros -> stuff 1; data ends in 1, then CRC 1111 -> five ones -> stuff 0;
    # that stuff 0 and CRC 000 make four zeros, then 1: no more. 42 bits + 2 stuff + 13 tail = 57
    assert frame_bits(M(arbitration_id=0x555, is_extended_id=False, data=b"\x55")) == (57, 0)


def test_classic_extended_id0_no_data_is_74_bits():
    # SOF + 11-bit base: 12 zeros -> stuff after 5 and 10 (2); SRR IDE = 11; 18-bit extension, RTR, r1, r0,
    # DLC 0000: 25 zeros -> stuff after 5, 10, 15, 20, 25 (5); CRC 100011000010000 after that stuff 1:
    # no run reaches five. 54 bits + 7 stuff + 13 tail = 74
    assert frame_bits(M(arbitration_id=0, is_extended_id=True, data=b"")) == (74, 0)


def test_fd_id0_no_data_with_and_without_bit_rate_switch():
    # SOF + ID + RRS + IDE: 14 zeros -> stuff after 5 and 10, both before BRS. FDF 1, res 0, BRS 1.
    # With BRS: ESI 0 + DLC 0000 are five zeros but the fifth is the last bit before the CRC field,
    # where the fixed stuff bit replaces a dynamic one. Nominal: 17 + 2 = 19 bits, plus ACK slot, ACK
    # delimiter, 7 EOF, 3 intermission = 31. Data phase: ESI + DLC 5 bits, CRC field 4 + 17 + 6 fixed
    # stuff bits = 27, CRC delimiter 1 -> 33.
    assert frame_bits(M(arbitration_id=0, is_extended_id=False, data=b"", is_fd=True, bitrate_switch=True)) == (31, 33)
    # Without BRS: res BRS ESI DLC3 DLC2 are five zeros -> a third stuff bit; all at one rate:
    # 17 + 5 + 3 stuff + 27 + 1 + 12 = 65
    assert frame_bits(M(arbitration_id=0, is_extended_id=False, data=b"", is_fd=True, bitrate_switch=False)) == (65, 0)


def test_fd_20_byte_command_frame_of_0x55_bytes():
    # ID 0x100 = 001 0000 0000: SOF 0 + 00, 1, then ID7..ID0 + RRS + IDE = 10 zeros -> stuff after the
    # fifth and the tenth (2, before BRS). DLC for 20 bytes is 11 = 1011; 0x55 bytes alternate: no runs.
    # Nominal 17 + 2 + 12 = 31; data: ESI + DLC 5 + 160 data + CRC-21 field (4 + 21 + 7 fixed) 32 + CRC
    # delimiter 1 = 198 bits at the data rate. At 1/5 Mbit/s: 31 us + 39.6 us.
    m = M(arbitration_id=0x100, is_extended_id=False, data=b"\x55" * 20, is_fd=True, bitrate_switch=True)
    assert frame_bits(m) == (31, 198)
    assert frame_time_s(m, 1e6, 5e6) == pytest.approx(70.6e-6, abs=1e-12)


def test_fd_lengths_pad_to_the_next_valid_size():
    assert [fd_length(n) for n in (0, 8, 9, 13, 17, 21, 33, 64)] == [0, 8, 12, 16, 20, 24, 48, 64]
    with pytest.raises(ValueError):
        fd_length(65)


# ---------------------------------------------------------------- an independent reference
def _ref_crc(bits: str, poly: int, width: int, init: int = 0) -> str:
    reg = init
    for b in bits:
        fb = int(b) ^ (reg >> (width - 1)) & 1
        reg = (reg << 1) & ((1 << width) - 1)
        if fb:
            reg ^= poly
    return format(reg, f"0{width}b")


def _ref_stuff(bits: str, stuff_after_last: bool) -> list[int]:
    """The stuffed stream as a list of source indices (-1 for a stuff bit)."""
    out, last, run = [], None, 0
    for i, b in enumerate(bits):
        out.append(i)
        run = run + 1 if b == last else 1
        last = b
        if run == 5 and (stuff_after_last or i < len(bits) - 1):
            out.append(-1)
            last, run = ("1" if b == "0" else "0"), 1
    return out


def _ref_bits(fid: int, ext: bool, data: bytes, fd: bool, brs: bool) -> tuple[int, int]:
    """Builds the frame as a string of bits, field by field, and counts it."""
    if ext:  # SOF, base ID, SRR, IDE, extension
        arb = "0" + format(fid >> 18, "011b") + "11" + format(fid & 0x3FFFF, "018b")
    else:  # SOF, ID
        arb = "0" + format(fid, "011b")
    payload = "".join(format(b, "08b") for b in data)
    tail = 1 + 1 + 1 + 7 + 3
    if not fd:
        # standard: RTR IDE r0; extended: RTR r1 r0 -- three dominant bits either way
        stream = arb + "000" + format(len(data), "04b") + payload
        stream += _ref_crc(stream, 0x4599, 15)
        return len(_ref_stuff(stream, True)) + tail, 0
    dlc = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64].index(len(data))
    pre = arb + ("0" if ext else "00") + "10"  # RRS, (IDE for standard), FDF, res
    stream = pre + ("1" if brs else "0") + "0" + format(dlc, "04b") + payload  # BRS, ESI, DLC, data
    stuffed = _ref_stuff(stream, False)  # no dynamic stuff bit after the last data bit
    crc_field = 4 + (17 if len(data) <= 16 else 21)  # stuff count + parity, CRC
    fixed = (crc_field + 3) // 4  # one fixed stuff bit before the stuff count, then one every 4 bits
    if not brs:
        return len(stuffed) + crc_field + fixed + tail, 0
    nominal = stuffed.index(len(pre)) + 1  # up to and including BRS (stuff bits before it too)
    return nominal + tail - 1, len(stuffed) - nominal + crc_field + fixed + 1


@settings(max_examples=300, deadline=None)
@given(ext=st.booleans(), fid=st.integers(0, 0x1FFFFFFF), n=st.integers(0, 8), seed=st.integers(0, 2 ** 32),
       fd=st.booleans(), brs=st.booleans(), fd_len=st.sampled_from([0, 1, 8, 12, 16, 20, 32, 64]))
def test_frame_bits_match_a_bit_string_reference(ext, fid, n, seed, fd, brs, fd_len):
    fid = fid if ext else fid & 0x7FF
    rng = random.Random(seed)
    size = fd_len if fd else n
    data = bytes(rng.choice((0x00, 0xFF, 0x55, rng.randrange(256))) for _ in range(size))
    m = M(arbitration_id=fid, is_extended_id=ext, data=data, is_fd=fd, bitrate_switch=brs and fd)
    assert frame_bits(m) == _ref_bits(fid, ext, data, fd, brs and fd)


@settings(max_examples=200, deadline=None)
@given(fid=st.integers(0, 0x7FF), data=st.binary(min_size=0, max_size=8))
def test_classic_frames_lie_between_the_unstuffed_and_worst_case_lengths(fid, data):
    n = len(data)
    bits, _ = frame_bits(M(arbitration_id=fid, is_extended_id=False, data=data))
    # 47 + 8n bits without stuffing; at most one stuff bit per 4 bits of the 34 + 8n stuffed ones after
    # the first (an 8-byte frame: 111 to 135, as DESIGN.md says)
    assert 47 + 8 * n <= bits <= 47 + 8 * n + (34 + 8 * n - 1) // 4


# ---------------------------------------------------------------- arbitration and delivery
def _bus(cycle_s=1e-3, cyclic=frozenset()):
    bus = TimedBus(1_000_000, 5_000_000, cycle_s, cyclic)
    for name in ("a", "b", "c"):
        bus.add_node(name)
    return bus


def test_lowest_id_wins_and_every_frame_arrives_at_its_end_of_frame():
    bus = _bus()
    f1 = M(arbitration_id=0x300, is_extended_id=False, data=b"\x00" * 8)
    f2 = M(arbitration_id=0x100, is_extended_id=False, data=b"\x00" * 8)
    f3 = M(arbitration_id=0x200, is_extended_id=False, data=b"\x00" * 8)
    for sender, f in (("a", f1), ("b", f2), ("c", f3)):
        bus.send(sender, f, 0.0)
    bus.run_until(1e-3)
    got = bus.receive("a")  # a hears b's and c's frames, never its own
    assert [m.arbitration_id for m in got] == [0x100, 0x200]
    t = 0.0
    expected = []
    for f in (f2, f3, f1):  # back to back, each frame_bits long, received 3 bits (intermission) before its end
        bits = frame_bits(f)[0]
        expected.append(t + (bits - 3) * 1e-6)
        t += bits * 1e-6
    assert [m.timestamp for m in got] == pytest.approx(expected[:2], abs=1e-12)
    assert bus.receive("b")[-1].timestamp == pytest.approx(expected[2], abs=1e-12)


def test_a_frame_in_transmission_is_not_preempted_by_a_higher_priority_one():
    bus = _bus()
    low = M(arbitration_id=0x700, is_extended_id=False, data=b"\x00" * 8)
    high = M(arbitration_id=0x001, is_extended_id=False, data=b"")
    bus.send("a", low, 0.0)
    bus.send("b", high, 10e-6)  # ready while 0x700 is on the wire
    bus.run_until(1e-3)
    got = bus.receive("c")
    assert [m.arbitration_id for m in got] == [0x700, 0x001]
    assert got[1].timestamp == pytest.approx((frame_bits(low)[0] + frame_bits(high)[0] - 3) * 1e-6, abs=1e-12)
    # its latency: from ready to received
    assert bus.latency_max_by_id[0x001] == pytest.approx(got[1].timestamp - 10e-6, abs=1e-12)


def test_a_standard_frame_beats_an_extended_one_with_the_same_base_id():
    bus = _bus()
    bus.send("a", M(arbitration_id=0x123 << 18, is_extended_id=True, data=b""), 0.0)
    bus.send("b", M(arbitration_id=0x123, is_extended_id=False, data=b""), 0.0)
    bus.run_until(1e-3)
    assert [m.is_extended_id for m in bus.receive("c")] == [False, True]


def test_acceptance_filters_and_a_frame_still_in_flight_at_the_window_end():
    bus = TimedBus(1_000_000, None, 1e-3, frozenset())
    bus.add_node("tx")
    bus.add_node("picky", accept=frozenset({0x111}))
    bus.add_node("all")
    m = M(arbitration_id=0x222, is_extended_id=False, data=b"\x00" * 8)
    bus.send("tx", m, 0.0)
    bus.run_until(50e-6)  # the frame started, it is not over
    assert bus.receive("all") == []
    bus.run_until(1e-3)
    assert [f.arbitration_id for f in bus.receive("all")] == [0x222]
    assert bus.receive("picky") == []


def test_cyclic_frames_replace_their_unsent_predecessor_event_frames_queue():
    bus = _bus(cyclic=frozenset({0x150}))
    bus.send("a", M(arbitration_id=0x010, is_extended_id=False, data=b"\x00" * 8), 0.0)  # occupies the bus
    for k in range(3):
        bus.send("b", M(arbitration_id=0x150, is_extended_id=False, data=bytes([k])), 1e-6)
        bus.send("c", M(arbitration_id=0x151, is_extended_id=False, data=bytes([k])), 1e-6)
    bus.run_until(1e-3)
    got = [(m.arbitration_id, m.data[0]) for m in bus.receive("a")]
    assert got == [(0x150, 2), (0x151, 0), (0x151, 1), (0x151, 2)]
    assert bus.nodes["b"].overwritten == 2 and bus.overwritten_by_id[0x150] == 2


# ---------------------------------------------------------------- fault confinement
def test_crc_errors_raise_tec_by_8_make_the_node_error_passive_then_bus_off():
    bus = _bus()
    bus.rules.append(FrameRule("corrupt", frozenset({0x120}), 0.0, 1.0, 1.0, random.Random(1)))
    bus.send("a", M(arbitration_id=0x120, is_extended_id=False, data=b"\x00" * 8), 0.0)
    states = []
    for k in range(1, 40):
        bus.run_until(k * 1e-3)
        states.append((bus.nodes["a"].tec, bus.nodes["a"].state))
    a = bus.nodes["a"]
    assert a.state is ErrorState.BUS_OFF and a.tec == 256 and a.tx_errors == 32
    assert bus.error_frames == 32
    assert bus.nodes["b"].rec == 32 and bus.nodes["b"].state is ErrorState.ACTIVE
    # TEC 8, 16, ... : passive from 16 errors (128) on
    passive_tecs = [tec for tec, s in states if s is ErrorState.PASSIVE]
    assert passive_tecs and min(passive_tecs) >= 128 and max(passive_tecs) <= 255
    assert bus.receive("b") == []  # a corrupted frame reaches nobody
    bus.send("a", M(arbitration_id=0x121, is_extended_id=False, data=b""), 0.05)
    assert a.lost >= 1  # a bus-off node sends nothing


def test_each_retransmission_costs_the_frame_up_to_ack_plus_an_error_frame():
    bus = _bus()
    m = M(arbitration_id=0x120, is_extended_id=False, data=b"\x00" * 8)
    bus.rules.append(FrameRule("corrupt", frozenset({0x120}), 0.0, 1.0, 1.0, random.Random(1)))
    rule = bus.rules[0]
    bus.send("a", m, 0.0)
    bus.run_until(20e-6)  # the first attempt started (and failed); the retry waits for the bus
    assert bus.error_frames == 1
    rule.end_s = 0.0  # the disturbance is gone: the next attempt succeeds
    bus.run_until(1e-3)
    got = bus.receive("b")
    assert len(got) == 1
    bits = frame_bits(m)[0]
    assert got[0].timestamp == pytest.approx(((bits - 10 + 14 + 3) + bits - 3) * 1e-6, abs=1e-12)
    assert bus.nodes["a"].tec == 7  # +8 for the error, -1 for the success
    assert bus.nodes["b"].rec == 0  # +1 for the error, -1 for the good frame


def test_a_bus_off_node_recovers_after_128_times_11_recessive_bits_only_if_allowed():
    bus = TimedBus(1_000_000, None, 1e-3, frozenset())
    bus.add_node("a", NodeConfig(auto_recovery=True))
    bus.add_node("b")
    bus.nodes["a"].transceiver_fault = True
    bus.send("a", M(arbitration_id=0x120, is_extended_id=False, data=b""), 0.0)
    bus.run_until(1.2e-3)  # 32 error frames of 31 bits: bus off at 1.088 ms (an idle bus would recover it by 2.49)
    a = bus.nodes["a"]
    assert a.state is ErrorState.BUS_OFF
    a.transceiver_fault = False
    t_off = a.bus_off_at_s
    bus.send("b", M(arbitration_id=0x130, is_extended_id=False, data=b""), t_off + 128 * 11e-6 - 20e-6)
    bus.run_until(t_off + 128 * 11e-6 - 10e-6)
    assert a.state is ErrorState.BUS_OFF  # not yet: the idle time before b's frame is short of 128 x 11 bits
    bus.run_until(t_off + 0.01)
    bus.send("b", M(arbitration_id=0x131, is_extended_id=False, data=b""), t_off + 0.01)
    bus.run_until(t_off + 0.02)
    assert a.state is ErrorState.ACTIVE and a.tec == 0 and a.rec == 0


def test_bus_load_is_the_frame_time_per_cycle():
    bus = _bus(cycle_s=1e-3)
    m = M(arbitration_id=0x111, is_extended_id=False, data=bytes(range(8)))
    for k in range(10):
        bus.send("a", M(arbitration_id=0x111, is_extended_id=False, data=bytes(range(8))), k * 1e-3)
        bus.run_until((k + 1) * 1e-3)
    s = bus.stats(10e-3)
    assert s["load_mean"] == pytest.approx(frame_bits(m)[0] * 1e-6 / 1e-3, abs=1e-4)
    assert s["frames_per_s"]["0x111"] == 1000.0
    assert s["nodes"][0]["tx_frames"] == 10


def test_a_node_first_met_as_a_sender_only_transmits_so_nothing_piles_up_unread():
    bus = _bus()
    bus.send("outside", M(arbitration_id=0x321, is_extended_id=False, data=b"\x01"), 0.0)  # e.g. another process
    for k in range(50):
        bus.send("a", M(arbitration_id=0x111, is_extended_id=False, data=bytes(8)), k * 1e-3)
        bus.run_until((k + 1) * 1e-3)
    assert bus.nodes["outside"].inbox == [] and bus.nodes["outside"].tx_frames == 1
    assert len(bus.receive("b")) == 51


# ---- the review of the bus model (each fails on the model before it)

def test_rec_falls_on_every_good_frame_whatever_the_acceptance_filter_takes():
    # GIVEN 5 % CRC errors on a sensor frame for 3 s and a host that accepts only its own answers
    bus = TimedBus(1_000_000, None, 1e-3, frozenset())
    bus.add_node("joint5")
    bus.add_node("host", accept=frozenset({0x581}))
    bus.rules.append(FrameRule("corrupt", frozenset({0x115}), 0.0, 3.0, 0.05, random.Random(5)))
    for k in range(3000):
        bus.send("joint5", M(arbitration_id=0x115, is_extended_id=False, data=bytes(8)), k * 1e-3)
        bus.run_until((k + 1) * 1e-3)
    host = bus.nodes["host"]
    # THEN ISO 11898-1's +1 per error, -1 per good frame keeps the host's REC near 0, error active
    assert bus.error_frames > 100 and host.rec <= 2 and host.state is ErrorState.ACTIVE
    assert host.inbox == []  # its filter still passes nothing on


def test_a_bus_off_node_recovers_on_an_idle_bus_after_exactly_128_times_11_bits():
    bus = TimedBus(1_000_000, None, 1e-3, frozenset())
    bus.add_node("a", NodeConfig(auto_recovery=True))
    bus.add_node("b")
    a = bus.nodes["a"]
    a.transceiver_fault = True
    bus.send("a", M(arbitration_id=0x120, is_extended_id=False, data=b""), 0.0)
    bus.run_until(2e-3)
    assert a.state is ErrorState.BUS_OFF
    t_off = a.bus_off_at_s
    # its last error frame's 11-bit tail (error delimiter, intermission) is the first of the 128 sequences
    expected = t_off - 11e-6 + 128 * 11e-6
    bus.run_until(expected - 0.5e-6)
    assert a.state is ErrorState.BUS_OFF
    bus.run_until(expected + 0.5e-6)  # nothing else on the bus: idle time alone
    assert a.state is ErrorState.ACTIVE and a.recovered_at_s == pytest.approx(expected, abs=1e-12)


def test_the_tail_of_every_error_frame_counts_towards_bus_off_recovery():
    # GIVEN node a bus off, then an error storm from six other nodes (no idle gap, no good frame)
    bus = TimedBus(1_000_000, None, 1e-3, frozenset())
    bus.add_node("a", NodeConfig(auto_recovery=True))
    a = bus.nodes["a"]
    a.transceiver_fault = True
    bus.send("a", M(arbitration_id=0x7F0, is_extended_id=False, data=b""), 0.0)
    bus.run_until(2e-3)
    assert a.state is ErrorState.BUS_OFF
    errors = []
    bus.add_tap(lambda m, s: errors.append(m.timestamp) if m.is_error_frame and s != "a" else None)
    for i in range(6):
        bus.add_node(f"c{i}")
        bus.nodes[f"c{i}"].transceiver_fault = True
        bus.send(f"c{i}", M(arbitration_id=0x100 + i, is_extended_id=False, data=b""), 2e-3)
    bus.run_until(20e-3)
    # THEN a recovers during the storm: its own tail plus 127 error-frame tails make the 128 (the storm goes on,
    # so its REC climbs again afterwards)
    assert a.recovered_at_s is not None and a.bus_off_count == 1
    idle = int((2e-3 - (a.bus_off_at_s - 11e-6)) / 11e-6 + 1e-9)  # its own tail and the idle bus before the storm
    assert 0 < idle < 128
    assert sum(1 for t in errors if t < a.recovered_at_s) == 128 - idle  # the last one's tail completes the 128


def test_a_classic_frame_with_dlc_9_to_15_is_counted_with_the_dlc_it_sends():
    for dlc in (9, 12, 15):
        data = bytes(range(8))
        m = M(arbitration_id=0x123, is_extended_id=False, data=data, dlc=dlc, check=False)
        stream = "0" + format(0x123, "011b") + "000" + format(dlc, "04b") + "".join(format(b, "08b") for b in data)
        stream += _ref_crc(stream, 0x4599, 15)
        assert frame_bits(m) == (len(_ref_stuff(stream, True)) + 13, 0)


def test_cycle_load_keeps_a_bounded_window_and_exact_totals():
    from hil_sim.canbus import CycleLoad
    load = CycleLoad(1e-3, keep_cycles=100)
    rng = random.Random(3)
    per_cycle = [rng.uniform(0, 0.9e-3) for _ in range(5000)]
    for k, busy in enumerate(per_cycle):
        load.add(k * 1e-3, k * 1e-3 + busy)
    assert len(load.busy) <= 201  # not one entry per cycle of the run
    assert load.mean(5.0) == pytest.approx(sum(per_cycle) / 5.0, rel=1e-9)
    assert load.peak() == pytest.approx(max(per_cycle) / 1e-3, rel=1e-9)
    mean, peak = load.window(4900, 5000)
    assert mean == pytest.approx(sum(per_cycle[4900:]) / 100 / 1e-3, rel=1e-9)


def test_serve_statistics_stream_in_fixed_memory_and_match_the_sorted_list():
    from hil_sim.serve import Durations
    d = Durations(max_s=0.01)
    rng = random.Random(4)
    xs = [rng.expovariate(1 / 300e-6) for _ in range(20000)]
    for x in xs:
        d.add(x)
    size = len(d.bins)
    for x in xs:
        d.add(x)
    assert len(d.bins) == size
    xs2 = sorted(xs + xs)
    for p in (0.5, 0.99):
        exact = xs2[int(p * len(xs2))] * 1e6
        assert exact - 1.0 <= d.percentile_us(p) <= exact
    assert d.max_s == max(xs)
