"""
ApproximateTimePairer's queues: overflow, duplicate stamps, the byte bound.

A full queue evicts the smallest stamp (message_filters' rule), a
duplicate stamp replaces the queued message in its place, and the byte
bound evicts the oldest clouds over all inputs; every eviction is counted.
"""

from lie_registration.rosmsg.sync import ApproximateTimePairer
from rosmsg.test_sync import MS, S


def test_overflow_evicts_smallest_stamp_not_oldest_arrival():
    """queue_size overflow drops the smallest stamp and counts it."""
    pairer = ApproximateTimePairer(2, queue_size=2, slop=0.01)
    pairer.add(0, 3 * S, "s3")
    pairer.add(0, 1 * S, "s1")
    pairer.add(0, 2 * S, "s2")     # third: evicts stamp 1 (arrived second)
    assert pairer.dropped == (1, 0)
    assert pairer.pending() == (2, 0)
    assert pairer.add(1, 1 * S, "t1") is None     # s1 is gone
    assert pairer.add(1, 3 * S, "t3") == ("s3", "t3")
    assert pairer.add(1, 2 * S, "t2") == ("s2", "t2")
    assert pairer.dropped == (1, 0)
    assert pairer.pending() == (0, 1)


def test_new_message_evicted_at_once_cannot_match():
    """A new message older than a full queue is evicted itself, unmatched."""
    pairer = ApproximateTimePairer(2, queue_size=2, slop=0.1)
    pairer.add(1, 0, "t0")
    pairer.add(0, 5 * S, "s5")
    pairer.add(0, 6 * S, "s6")
    assert pairer.add(0, 0, "s0") is None          # would pair with t0
    assert pairer.dropped == (1, 0)
    assert pairer.pending() == (2, 1)


def test_dropped_counts_per_input():
    """Each input counts its own evictions."""
    pairer = ApproximateTimePairer(2, queue_size=3, slop=0.001)
    for k in range(10):
        pairer.add(0, k * S, k)
    for k in range(5):
        pairer.add(1, k * S + 500 * MS, k)
    assert pairer.dropped == (7, 2)
    assert pairer.pending() == (3, 3)
    assert pairer.matched == 0


def test_duplicate_stamp_replaces_and_counts():
    """A second message with a queued stamp replaces the first."""
    pairer = ApproximateTimePairer(2, queue_size=3, slop=0.1)
    pairer.add(0, S, "first")
    assert pairer.add(0, S, "second") is None
    assert pairer.dropped == (1, 0)
    assert pairer.pending() == (1, 0)
    assert pairer.add(1, S, "t") == ("second", "t")
    assert pairer.pending() == (0, 0)


def test_duplicate_full_queue_does_not_evict():
    """Replacing a duplicate does not grow the queue, so nothing else goes."""
    pairer = ApproximateTimePairer(2, queue_size=2, slop=0.1)
    pairer.add(0, 1 * S, "a")
    pairer.add(0, 2 * S, "b")
    pairer.add(0, 1 * S, "a2")
    assert pairer.dropped == (1, 0)
    assert pairer.add(1, 1 * S, "t") == ("a2", "t")


def test_equal_distance_tie_goes_to_earlier_insertion():
    """Two candidates at the same distance: the first inserted wins."""
    pairer = ApproximateTimePairer(2, queue_size=5, slop=0.1)
    pairer.add(1, S + 30 * MS, "late")
    pairer.add(1, S - 30 * MS, "early")
    assert pairer.add(0, S, "s") == ("s", "late")

    pairer = ApproximateTimePairer(2, queue_size=5, slop=0.1)
    pairer.add(1, S - 30 * MS, "early")
    pairer.add(1, S + 30 * MS, "late")
    assert pairer.add(0, S, "s") == ("s", "early")


def test_replaced_duplicate_keeps_its_insertion_place():
    """A replaced stamp keeps its original place in the tie order (dict semantics)."""
    pairer = ApproximateTimePairer(2, queue_size=5, slop=0.1)
    pairer.add(1, S - 30 * MS, "early")
    pairer.add(1, S + 30 * MS, "late")
    pairer.add(1, S - 30 * MS, "early2")
    assert pairer.add(0, S, "s") == ("s", "early2")


def test_re_added_stamp_goes_to_the_end():
    """A stamp matched (removed) and queued again counts as a new insertion."""
    pairer = ApproximateTimePairer(2, queue_size=5, slop=0.1)
    pairer.add(1, S - 30 * MS, "early")
    pairer.add(1, S + 30 * MS, "late")
    assert pairer.add(0, S - 30 * MS, "x") == ("x", "early")
    pairer.add(1, S - 30 * MS, "early-again")
    assert pairer.add(0, S, "s") == ("s", "late")


def test_byte_bound_evicts_the_oldest_clouds_over_all_inputs():
    """max_bytes bounds memory: the smallest stamps go first, counted."""
    NS = 10 ** 9
    p = ApproximateTimePairer(2, queue_size=100, slop=0.01, max_bytes=350,
                              size_of=len)
    for k in range(5):                      # 5 x 100 bytes, never matching
        assert p.add(0, k * NS, b"x" * 100) is None
    assert p.queued_bytes == 300 and p.pending() == (3, 0)
    assert p.dropped_for_memory == 2 and p.dropped == (2, 0)
    assert p.add(1, 10 * NS, b"y" * 100) is None     # evicts stamp 2 of 0
    assert p.pending() == (2, 1) and p.queued_bytes == 300
    # Stamp 3 makes room for it, then the match frees both of its bytes.
    assert p.add(1, 4 * NS, b"z" * 100) is not None
    assert p.queued_bytes == 100 and p.dropped_for_memory == 4
    p.reset()
    assert p.queued_bytes == 0


def test_a_single_cloud_larger_than_the_bound_stays_queued():
    """The bound never evicts the only message queued."""
    p = ApproximateTimePairer(2, queue_size=10, slop=0.01, max_bytes=10,
                              size_of=len)
    assert p.add(0, 10 ** 9, b"x" * 100) is None
    assert p.pending() == (1, 0) and p.dropped_for_memory == 0
