"""
Tests of lie_registration.rosmsg.sync, the message_filters-style pairing.

The expected behaviour is that of message_filters' Python
ApproximateTimeSynchronizer (ros2/message_filters, jazzy,
src/message_filters/__init__.py), as summarised in the sync module
docstring: pairing, the slop, three inputs, bad arguments, threads.
test_sync_model.py compares it with a brute-force model on random
arrivals, test_sync_queues.py checks its queues.
"""

import itertools
import random
import threading
from types import SimpleNamespace

from lie_registration.rosmsg.sync import ApproximateTimePairer, stamp_to_ns
import pytest

MS = 1000 * 1000
S = 1000 * MS


class Msg:
    """A stand-in message: a header with a stamp, and a name."""

    def __init__(self, name, ns):
        self.name = name
        self.header = SimpleNamespace(stamp=SimpleNamespace(sec=ns // S, nanosec=ns % S))

    def __repr__(self):
        return "Msg(%r)" % (self.name,)


# ---------------------------------------------------------------- basics


def test_pairs_equal_stamps_queue_size_one():
    """Pair each (t, t) as the reference's first test does."""
    pairer = ApproximateTimePairer(2, queue_size=1, slop=0.1)
    for t in range(10):
        a, b = Msg("a%d" % t, t * S), Msg("b%d" % t, t * S)
        assert pairer.add(0, t * S, a) is None
        assert pairer.add(1, t * S, b) == (a, b)
    assert pairer.matched == 10
    assert pairer.dropped == (0, 0)
    assert pairer.pending() == (0, 0)


def test_scrambled_sequences_recombine():
    """Shuffle both inputs (out-of-order arrivals); every pair is found."""
    rnd = random.Random(0)
    for n in range(1, 10):
        pairer = ApproximateTimePairer(2, queue_size=n, slop=0.1)
        seq0 = [Msg("a%d" % t, t * S) for t in range(n)]
        seq1 = [Msg("b%d" % t, t * S) for t in range(n)]
        out = []
        for m in rnd.sample(seq0, n):
            assert pairer.add(0, stamp_to_ns(m.header.stamp), m) is None
        for m in rnd.sample(seq1, n):
            got = pairer.add(1, stamp_to_ns(m.header.stamp), m)
            assert got is not None
            out.append(got)
        assert set(out) == set(zip(seq0, seq1))
        assert pairer.dropped == (0, 0)


def test_out_of_order_arrival_pairs_with_closest():
    """A late, older message pairs with the nearest queued stamp."""
    pairer = ApproximateTimePairer(2, queue_size=5, slop=0.1)
    for t in (100, 200, 300):
        assert pairer.add(1, t * MS, "t%d" % t) is None
    assert pairer.add(0, 290 * MS, "s290") == ("s290", "t300")
    assert pairer.add(0, 110 * MS, "s110") == ("s110", "t100")
    assert pairer.add(0, 180 * MS, "s180") == ("s180", "t200")
    assert pairer.pending() == (0, 0)


def test_unmatched_messages_stay_queued_and_match_later():
    """Only matched messages leave; an older unmatched one can still match."""
    pairer = ApproximateTimePairer(2, queue_size=10, slop=0.1)
    assert pairer.add(0, 0, "s0") is None
    assert pairer.add(1, 1 * S, "t1") is None
    assert pairer.pending() == (1, 1)
    assert pairer.add(0, 1 * S + 50 * MS, "s1") == ("s1", "t1")
    assert pairer.pending() == (1, 0)
    assert pairer.add(1, 20 * MS, "t0") == ("s0", "t0")
    assert pairer.pending() == (0, 0)
    assert pairer.dropped == (0, 0)
    assert pairer.matched == 2


def test_one_set_per_arrival():
    """An arrival matches one set; the other candidates keep waiting."""
    pairer = ApproximateTimePairer(2, queue_size=10, slop=0.1)
    pairer.add(1, 1000 * MS, "t-a")
    pairer.add(1, 1030 * MS, "t-b")
    assert pairer.add(0, 1020 * MS, "s") == ("s", "t-b")
    assert pairer.pending() == (0, 1)


# ---------------------------------------------------------------- slop


@pytest.mark.parametrize("delta, matches", [
    (100 * MS - 1, True),     # just inside
    (100 * MS, False),        # exactly at slop: the spread test is strict
    (100 * MS + 1, False),    # just outside
    (0, True),
])
@pytest.mark.parametrize("sign", [1, -1])
def test_slop_boundary_two_inputs(delta, matches, sign):
    """Two inputs pair iff |t0 - t1| < slop (strictly)."""
    pairer = ApproximateTimePairer(2, queue_size=3, slop=0.1)
    t0 = 5 * S
    assert pairer.slop_ns == 100 * MS
    assert pairer.add(0, t0, "a") is None
    got = pairer.add(1, t0 + sign * delta, "b")
    assert got == (("a", "b") if matches else None)


@pytest.mark.parametrize("spread, matches", [
    (60 * MS - 1, True), (60 * MS, False), (60 * MS + 1, False)])
def test_slop_boundary_three_inputs(spread, matches):
    """Each stamp is within slop of the new one, yet the spread must be < slop."""
    pairer = ApproximateTimePairer(3, queue_size=3, slop=0.06)
    base = 7 * S
    pairer.add(0, base, "a")
    pairer.add(1, base + spread, "b")
    got = pairer.add(2, base + spread // 2, "c")
    assert got == (("a", "b", "c") if matches else None)


def test_zero_slop_never_matches():
    """slop=0: not even equal stamps match (max - min < 0 is never true)."""
    pairer = ApproximateTimePairer(2, queue_size=3, slop=0.0)
    assert pairer.add(0, 10, "a") is None
    assert pairer.add(1, 10, "b") is None
    assert pairer.pending() == (1, 1)
    assert pairer.matched == 0


def test_slop_conversion_matches_rclpy_duration():
    """The slop becomes nanoseconds exactly as rclpy's Duration(seconds=...)."""
    from rclpy.duration import Duration
    values = [0, 1, 0.1, 0.05, 0.3, 0.7, 1.0 / 3.0, 1e-9, 2.5e-9, 0.123456789,
              2.675, 1e-3 * 7, 12.34]
    values += [k / 1000.0 for k in range(0, 2000, 7)]
    for slop in values:
        assert ApproximateTimePairer(slop=slop).slop_ns == Duration(seconds=slop).nanoseconds


# ---------------------------------------------------------------- 3 inputs


def test_three_inputs_complete_in_any_order():
    """A set forms only when the last input arrives; output is in input order."""
    for order in itertools.permutations(range(3)):
        pairer = ApproximateTimePairer(3, queue_size=4, slop=0.05)
        stamps = {0: S, 1: S + 10 * MS, 2: S - 20 * MS}
        results = [pairer.add(i, stamps[i], "m%d" % i) for i in order]
        assert results[:2] == [None, None]
        assert results[2] == ("m0", "m1", "m2")


def test_first_product_combination_wins_not_smallest_spread():
    """The winner follows product order over distance-sorted candidates."""
    pairer = ApproximateTimePairer(3, queue_size=5, slop=10e-9)   # 10 ns
    pairer.add(0, 101, "a+1")     # distance 1 to the new stamp 100
    pairer.add(0, 95, "a-5")      # distance 5
    pairer.add(1, 94, "b-6")      # distance 6
    # (a+1, b-6, new): spread 7 < 10, tried first and taken, although
    # (a-5, b-6, new) has the smaller spread 6.
    assert pairer.add(2, 100, "c") == ("a+1", "b-6", "c")
    assert pairer.pending() == (1, 0, 0)


def test_first_combination_rejected_falls_through():
    """If the closest candidates spread too far, later combinations are tried."""
    pairer = ApproximateTimePairer(3, queue_size=5, slop=10e-9)
    pairer.add(0, 104, "a+4")     # distance 4
    pairer.add(0, 93, "a-7")      # distance 7
    pairer.add(1, 93, "b-7")      # distance 7
    # (a+4, b-7): spread 11, too wide; (a-7, b-7, new): spread 7.
    assert pairer.add(2, 100, "c") == ("a-7", "b-7", "c")


def test_three_inputs_missing_candidate_in_one_queue():
    """No candidate within slop in one queue means no set."""
    pairer = ApproximateTimePairer(3, queue_size=5, slop=0.01)
    pairer.add(0, S, "a")
    pairer.add(1, 2 * S, "b")
    assert pairer.add(2, S, "c") is None
    assert pairer.add(1, S, "b1") == ("a", "b1", "c")


# ---------------------------------------------------------------- misc


def test_reset():
    """reset() empties the queues and, by default, the counters."""
    pairer = ApproximateTimePairer(2, queue_size=1, slop=0.1)
    pairer.add(0, 0, "a")
    pairer.add(0, S, "b")
    pairer.add(1, S, "c")
    pairer.add(1, 5 * S, "d")
    assert (pairer.dropped, pairer.matched, pairer.pending()) == ((1, 0), 1, (0, 1))
    pairer.reset(clear_counters=False)
    assert (pairer.dropped, pairer.matched, pairer.pending()) == ((1, 0), 1, (0, 0))
    pairer.add(1, 5 * S, "d")
    pairer.reset()
    assert (pairer.dropped, pairer.matched, pairer.pending()) == ((0, 0), 0, (0, 0))
    assert pairer.add(0, 5 * S, "e") is None


@pytest.mark.parametrize("kwargs, name", [
    ({"queue_size": 0}, "queue_size"),
    ({"queue_size": -3}, "queue_size"),
    ({"queue_size": 2.5}, "queue_size"),
    ({"slop": -0.001}, "slop"),
    ({"slop": float("nan")}, "slop"),
    ({"slop": float("inf")}, "slop"),
    ({"slop": "0.1"}, "slop"),
    ({"num_inputs": 1}, "num_inputs"),
])
def test_invalid_parameters(kwargs, name):
    """Bad constructor arguments raise ValueError naming the parameter."""
    with pytest.raises(ValueError, match=name):
        ApproximateTimePairer(**kwargs)


def test_invalid_add_arguments():
    """A bad index or a non-integer stamp raises ValueError naming it."""
    pairer = ApproximateTimePairer(2)
    with pytest.raises(ValueError, match="index"):
        pairer.add(2, 0, "x")
    with pytest.raises(ValueError, match="index"):
        pairer.add(-1, 0, "x")
    with pytest.raises(ValueError, match="stamp_ns"):
        pairer.add(0, 1.5, "x")
    assert pairer.pending() == (0, 0)


def test_concurrent_adds_keep_counts_consistent():
    """Many threads: every message is matched, dropped or still queued."""
    pairer = ApproximateTimePairer(2, queue_size=4, slop=0.002)
    per_thread = 2000
    matches = []
    lock = threading.Lock()

    def feed(index, seed):
        rnd = random.Random(seed)
        for k in range(per_thread):
            stamp = k * MS + rnd.randint(0, 3 * MS)
            got = pairer.add(index, stamp, (index, stamp, seed, k))
            if got is not None:
                with lock:
                    matches.append(got)

    threads = [threading.Thread(target=feed, args=(i % 2, i)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    total = 4 * per_thread
    assert len(matches) == pairer.matched > 0
    assert 2 * pairer.matched + sum(pairer.dropped) + sum(pairer.pending()) == total
    for a, b in matches:
        assert a[0] == 0 and b[0] == 1
        assert abs(a[1] - b[1]) < pairer.slop_ns


def test_stamp_to_ns_duck_typing():
    """sec/nanosec objects and nanoseconds objects both convert."""
    assert stamp_to_ns(SimpleNamespace(sec=3, nanosec=25)) == 3 * S + 25
    assert stamp_to_ns(SimpleNamespace(nanoseconds=42)) == 42
    assert stamp_to_ns(SimpleNamespace(sec=0, nanosec=0)) == 0
    for bad in (SimpleNamespace(sec=-1, nanosec=0), SimpleNamespace(sec=1, nanosec=-1),
                SimpleNamespace(sec=1.5, nanosec=0), SimpleNamespace(nanoseconds=-5),
                SimpleNamespace(sec=1), 12345, None):
        with pytest.raises(ValueError, match="stamp"):
            stamp_to_ns(bad)


@pytest.mark.ros
def test_stamp_to_ns_rclpy_types():
    """builtin_interfaces Time and rclpy Time agree with rclpy's own conversion."""
    from builtin_interfaces.msg import Time as TimeMsg
    from rclpy.time import Time
    msg = TimeMsg(sec=1700000000, nanosec=123456789)
    assert stamp_to_ns(msg) == Time.from_msg(msg).nanoseconds == 1700000000123456789
    assert stamp_to_ns(Time(seconds=2, nanoseconds=7)) == 2 * S + 7
