"""Links over real loopback sockets (port 0, deadlines): delivery, addressing, bad input,
counters."""
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_py.base.errors import UserError
from firmware_py.base.structs import NeighbourState, VehicleState
from hil_tests.support.bridge_helpers import drain_pairs
from mavlink_bridge import open_link
from mavlink_bridge.codec import encode_neighbour


def test_port_zero_binds_a_free_port_and_context_manager_closes():
    with open_link("udpin:127.0.0.1:0", sysid=1, compid=1) as link:
        assert link.local_port > 0
        fd = link.fileno()
    assert link.closed
    with pytest.raises(OSError):
        os.fstat(fd)


@pytest.mark.parametrize("url", ["udpin:127.0.0.1", "bogus:1:2", "udpin:127.0.0.1:99999",
                                 "tcp:127.0.0.1:x", "serial:/nonexistent/tty:57600", "nocolon"])
def test_bad_urls_are_one_line_user_errors(url):
    with pytest.raises(UserError) as e:
        open_link(url, sysid=1, compid=1)
    assert "\n" not in str(e.value) and url.split(":")[0] in str(e.value)


def test_port_in_use_is_a_user_error():
    with open_link("udpin:127.0.0.1:0", sysid=1, compid=1) as a:
        with pytest.raises(UserError, match="in use"):
            open_link(f"udpin:127.0.0.1:{a.local_port}", sysid=1, compid=1)


def test_tcp_refused_is_a_user_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(UserError, match="refused"):
        open_link(f"tcp:127.0.0.1:{port}", sysid=1, compid=1)


def test_udpin_send_before_any_peer_is_counted_not_raised():
    with open_link("udpin:127.0.0.1:0", sysid=1, compid=1) as a:
        a.send_heartbeat()
        assert a.counters.tx_dropped["no_peer"] == 1 and a.counters.msgs_out == 1


def test_two_links_exchange_10000_messages_none_lost(pair):
    """Paced in bursts of 100 (what a lockstep tick exchange looks like), both directions."""
    a, b = pair
    b.send_heartbeat()  # so that the udpin side knows where to answer
    drain_pairs(a, lambda out: len(out) >= 1)
    n_total, burst = 10_000, 100
    got_a, got_b = [], []
    nb = NeighbourState(1)
    st = VehicleState(1)
    for k in range(0, n_total, burst):
        for j in range(k, k + burst):
            nb.time_usec = j
            b.send_neighbour(nb)
            st.time_usec = j
            st.airspeed_m_s = 20.0
            a.send_state(st)  # two frames, one datagram
        drain_pairs(a, lambda out, k=k: len(out) >= k + burst, sink=got_a)
        drain_pairs(b, lambda out, k=k: len(out) >= 2 * (k + burst), sink=got_b)
    times_a = [m.time_usec for m, s in got_a if m.get_type() == "DEBUG_FLOAT_ARRAY"]
    assert times_a == list(range(n_total))
    states = [m.time_usec for m, s in got_b if s is not None]  # s is the reused buffer
    assert states == list(range(n_total))
    assert a.counters.seq_gaps == 0 and b.counters.seq_gaps == 0
    assert a.counters.rejected() == 0 and b.counters.rejected() == 0
    assert b.counters.in_by_type == {"LOCAL_POSITION_NED_COV": n_total,
                                     "HIL_STATE_QUATERNION": n_total}


def test_udpin_replies_to_the_peer_last_heard():
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as srv, \
            open_link("udpin:127.0.0.1:0", sysid=1, compid=1) as p1, \
            open_link("udpin:127.0.0.1:0", sysid=2, compid=1) as p2:
        # p1 and p2 talk to the server from their own bound ports
        s1 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        msg = mavlink.MAVLink_heartbeat_message(1, 1, 0, 0, 4, 3)
        p1._transport.peer = ("127.0.0.1", srv.local_port)
        p2._transport.peer = ("127.0.0.1", srv.local_port)
        p1.send(msg)
        drain_pairs(srv, lambda o: len(o) >= 1)
        srv.send_heartbeat()
        assert len(drain_pairs(p1, lambda o: len(o) >= 1)) == 1
        p2.send(msg)
        drain_pairs(srv, lambda o: len(o) >= 1)
        assert srv.peer == ("127.0.0.1", p2.local_port)
        srv.send_heartbeat()
        assert len(drain_pairs(p2, lambda o: len(o) >= 1)) == 1
        assert p1.recv_all() == []
        s1.close()


def test_tcp_and_tcpin_carry_messages_both_ways():
    with open_link("tcpin:127.0.0.1:0", sysid=250, compid=1) as srv:
        with open_link(f"tcp:127.0.0.1:{srv.local_port}", sysid=3, compid=1) as cli:
            for i in range(50):
                n = NeighbourState(3)
                n.time_usec = i
                cli.send_neighbour(n)
            got = drain_pairs(srv, lambda o: len(o) >= 50)
            assert [m.time_usec for m, _ in got] == list(range(50))
            srv.send_heartbeat()
            assert drain_pairs(cli, lambda o: len(o) >= 1)[0][0].get_type() == "HEARTBEAT"
            assert srv.counters.rejected() == 0


def test_tcp_stream_resyncs_after_garbage_and_split_frames():
    with open_link("tcpin:127.0.0.1:0", sysid=250, compid=1) as srv:
        raw = socket.create_connection(("127.0.0.1", srv.local_port))
        mav = mavlink.MAVLink(None, 9, 1)
        f = mavlink.MAVLink_heartbeat_message(1, 1, 0, 0, 4, 3).pack(mav)
        bad = bytearray(f)
        bad[-1] ^= 0xFF
        data = b"\x00\x01junk" + bytes(bad) + f
        for i in range(0, len(data), 3):  # frames split across reads
            raw.send(data[i:i + 3])
            time.sleep(0.001)
        got = drain_pairs(srv, lambda o: len(o) >= 1)
        assert len(got) == 1 and got[0][0].get_srcSystem() == 9
        assert srv.counters.crc_errors == 1
        raw.close()


def test_serial_link_over_a_pty():
    master, slave = os.openpty()
    try:
        with open_link(f"serial:{os.ttyname(slave)}:57600", sysid=1, compid=1) as link:
            mav = mavlink.MAVLink(None, 5, 1)
            os.write(master, mavlink.MAVLink_heartbeat_message(1, 1, 0, 0, 4, 3).pack(mav))
            got = drain_pairs(link, lambda o: len(o) >= 1)
            assert got[0][0].get_srcSystem() == 5
            link.send_heartbeat()
            time.sleep(0.05)
            data = os.read(master, 100)
            assert mavlink.MAVLink(None).parse_buffer(data)[0].get_srcSystem() == 1
    finally:
        os.close(master)
        os.close(slave)


def _good_nbr(seq_mav, t):
    n = NeighbourState(seq_mav.srcSystem)
    n.time_usec = t
    frame = encode_neighbour(n).pack(seq_mav)
    seq_mav.seq = (seq_mav.seq + 1) & 0xFF  # pack() alone does not advance it (send() does)
    return frame


def test_each_kind_of_bad_input_is_dropped_counted_and_the_next_good_message_comes_through():
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1, allowed_sysids={1, 2}) as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dst = ("127.0.0.1", rx.local_port)
        mav = mavlink.MAVLink(None, 1, 1)
        t = [0]

        def send_then_good(bad):
            tx.sendto(bad, dst)
            t[0] += 1
            tx.sendto(_good_nbr(mav, t[0]), dst)
            got = drain_pairs(rx, lambda o: len(o) >= 1, timeout_s=2.0)
            assert len(got) == 1 and got[0][1].time_usec == t[0]
            return rx.counters

        good = _good_nbr(mav, 0)
        c = send_then_good(os.urandom(40).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00"))
        assert c.parse_errors == 1
        c = send_then_good(good[:20])
        assert c.truncated == 1
        wrong_crc = bytearray(good)
        wrong_crc[-2] ^= 0x55
        c = send_then_good(bytes(wrong_crc))
        assert c.crc_errors == 1
        unknown = bytearray(good)
        unknown[7:10] = (60000).to_bytes(3, "little")  # no such message in common
        c = send_then_good(bytes(unknown))
        assert c.unknown_msgid == 1
        stranger = mavlink.MAVLink(None, 99, 1)
        c = send_then_good(_good_nbr(stranger, 5))
        assert c.dropped["unknown_sender"] == 1
        n = encode_neighbour(NeighbourState(1))
        n.data[0] = float("nan")
        c = send_then_good(n.pack(mav))
        assert c.dropped["non_finite"] == 1
        hac = mavlink.MAVLink_hil_actuator_controls_message(0, [3.0] + [0.0] * 15, 0, 1)
        c = send_then_good(hac.pack(mav))
        assert c.dropped["out_of_range"] == 1
        sor = mavlink.MAVLink_servo_output_raw_message(0, 0, *([2500] * 8))
        c = send_then_good(sor.pack(mav))
        assert c.dropped["out_of_range"] == 2
        # a valid frame ahead of garbage in one datagram is kept, the garbage counted
        t[0] += 1
        tx.sendto(_good_nbr(mav, t[0]) + b"\x01\x02\x03", dst)
        got = drain_pairs(rx, lambda o: len(o) >= 1, timeout_s=2.0)
        assert got[0][1].time_usec == t[0] and rx.counters.parse_errors == 2
        tx.close()


def test_sequence_gaps_count_lost_messages():
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as rx:
        mav = mavlink.MAVLink(None, 1, 1)
        frames = [_good_nbr(mav, i) for i in range(10)]
        for i, f in enumerate(frames):
            if i not in (3, 4, 7):
                rx.feed(f)
        assert rx.counters.seq_gaps == 3 and rx.counters.msgs_in == 7
        # wrap-around 255 → 0 is not a gap
        mav.seq = 255
        rx2 = open_link("udpin:127.0.0.1:0", sysid=250, compid=1)
        rx2.feed(_good_nbr(mav, 1))
        rx2.feed(_good_nbr(mav, 2))  # seq 0
        assert rx2.counters.seq_gaps == 0
        rx2.close()


def test_sequence_gaps_of_forwarded_senders_are_counted_apart():
    # peer_sysids: system 1 is at the other end; system 2's frames came through a router
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1, peer_sysids=(1,)) as rx:
        peer, other = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 2, 1)
        for i in range(6):
            f_peer, f_other = _good_nbr(peer, i), _good_nbr(other, i)
            if i != 2:
                rx.feed(f_peer)  # one lost
            if i % 3 == 0:
                rx.feed(f_other)  # two of three filtered out on the way
        assert rx.counters.seq_gaps == 1 and rx.counters.seq_gaps_forwarded == 2
        assert rx.counters.as_dict()["seq_gaps_forwarded"] == 2
    # default: the allowed senders are the peers; without either every sender is a peer
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1, allowed_sysids=(2,)) as rx:
        assert rx.peer_sysids == frozenset({2})
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as rx:
        assert rx.peer_sysids is None
        other = mavlink.MAVLink(None, 2, 1)
        rx.feed(_good_nbr(other, 0))
        other.seq = 5
        rx.feed(_good_nbr(other, 1))
        assert rx.counters.seq_gaps == 4 and rx.counters.seq_gaps_forwarded == 0


def test_non_finite_state_is_not_sent():
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as a:
        s = VehicleState(1)
        s.x_m = float("inf")
        assert a.send_state(s) is False
        assert a.counters.tx_dropped["non_finite"] == 1 and a.counters.msgs_out == 0


def test_mavlink1_frames_are_accepted():
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as rx:
        mav = mavlink.MAVLink(None, 4, 1)
        f = mavlink.MAVLink_heartbeat_message(1, 1, 0, 0, 4, 3).pack(mav, force_mavlink1=True)
        assert f[0] == 0xFE
        got = []
        rx.feed(f, lambda m, s: got.append(m))
        assert got[0].get_srcSystem() == 4


def test_hold_coalesces_into_one_datagram(pair):
    a, b = pair
    with b.hold():
        for _ in range(5):
            b.send_heartbeat()
    assert b.counters.datagrams_out == 1 and b.counters.msgs_out == 5
    got = drain_pairs(a, lambda o: len(o) >= 5)
    assert len(got) == 5 and a.counters.datagrams_in == 1


def test_state_without_its_float_channel_is_dropped_as_incomplete():
    with open_link("udpin:127.0.0.1:0", sysid=1, compid=1) as rx, \
            open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as tx:
        out = []
        tx._transport.write = lambda data, c: out.append(bytes(data)) or True
        s = VehicleState(1)
        s.time_usec = 4000
        tx.send_state(s)
        d = out[0]
        lpnc_len = 10 + d[1] + 2
        got = []
        rx.feed(d[lpnc_len:], lambda m, st: got.append(st))  # HIL_STATE_QUATERNION alone
        assert got == [] and rx.counters.dropped["incomplete"] == 1
        rx.feed(d, lambda m, st: got.append(st))
        assert got[-1] is not None and got[-1].time_usec == 4000


def test_poll_returns_under_a_flood():
    from mavlink_bridge.link import MAX_READS_PER_POLL
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mav = mavlink.MAVLink(None, 1, 1)
        hb = mavlink.MAVLink_heartbeat_message(1, 1, 0, 0, 4, 3).pack(mav)
        for _ in range(MAX_READS_PER_POLL + 500):
            tx.sendto(hb, ("127.0.0.1", rx.local_port))
        n1 = rx.poll(lambda m, s: None)
        assert n1 <= MAX_READS_PER_POLL
        n2 = rx.poll(lambda m, s: None)
        assert n1 + n2 == rx.counters.msgs_in and rx.counters.rejected() == 0
        tx.close()
