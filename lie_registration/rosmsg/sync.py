"""
Pair messages from several topics by header stamp, without message_filters.

:class:`ApproximateTimePairer` behaves as message_filters' Python
``ApproximateTimeSynchronizer`` (ROS 2 Jazzy), which is not available as a
wheel.  Stamps are integer nanoseconds; the slop is truncated to them as
``rclpy.duration.Duration(seconds=slop)`` does.

1. Each input queues stamp -> message in insertion order; a repeated stamp
   replaces the queued message in its place.
2. Past ``queue_size`` the message with the smallest stamp is evicted (it may
   be the one that just arrived).
3. On an arrival, the candidates in every other queue are the stamps within
   ``slop`` of the new one, sorted by distance (stable); a queue without one
   means no match.
4. The combinations are tried in ``itertools.product`` order and the first
   whose spread is ``max - min < slop`` (strict) wins: the effective rule, so
   with ``slop == 0`` nothing matches.
5. Only the winning set leaves the queues; at most one set per arrival.

Unlike the reference, ``add`` returns the set instead of calling back under
the lock, drops are counted per input for diagnostics, and ``max_bytes``
bounds the bytes queued over all inputs (past it the smallest stamp of all
queues is evicted and counted in ``dropped_for_memory``).  Headerless
messages are the caller's to reject (``stamp_to_ns`` raises ValueError).
"""

import itertools
import math
import operator
import threading
from typing import Any, Callable, List, Optional, Tuple

NS_PER_S = 1000 * 1000 * 1000


def stamp_to_ns(stamp: Any) -> int:
    """
    Return a stamp as integer nanoseconds.

    Accept a ``builtin_interfaces/Time`` from rclpy or rosbags (anything
    with ``sec`` and ``nanosec``) or an ``rclpy.time.Time`` (anything with
    ``nanoseconds``), as message_filters does.  Raise ``ValueError`` for a
    negative stamp or an object that is not a time.
    """
    if hasattr(stamp, "nanoseconds"):
        ns = _as_int(stamp.nanoseconds, "stamp.nanoseconds")
    elif hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        sec = _as_int(stamp.sec, "stamp.sec")
        nanosec = _as_int(stamp.nanosec, "stamp.nanosec")
        if sec < 0 or nanosec < 0:
            raise ValueError(
                "stamp must not be negative, got sec=%d nanosec=%d" % (sec, nanosec))
        ns = sec * NS_PER_S + nanosec
    else:
        raise ValueError(
            "stamp must have sec and nanosec (or nanoseconds), got %r" % (stamp,))
    if ns < 0:
        raise ValueError("stamp must not be negative, got %d ns" % ns)
    return ns


def _as_int(value: Any, name: str) -> int:
    """Return value as an int, or raise ValueError naming it."""
    if isinstance(value, bool):
        raise ValueError("%s must be an integer, got %r" % (name, value))
    try:
        return operator.index(value)
    except TypeError:
        raise ValueError("%s must be an integer, got %r" % (name, value)) from None


def _slop_to_ns(slop: Any) -> int:
    """Return the slop in nanoseconds, converted as rclpy's Duration does."""
    if isinstance(slop, bool) or not isinstance(slop, (int, float)):
        raise ValueError("slop must be a number of seconds, got %r" % (slop,))
    if not math.isfinite(slop) or slop < 0:
        raise ValueError("slop must be finite and >= 0 seconds, got %r" % (slop,))
    return int(slop * NS_PER_S)


class ApproximateTimePairer:
    """
    Match messages of several inputs whose stamps lie within a slop.

    The rules are those of message_filters' ApproximateTimeSynchronizer;
    see the module docstring.  Safe to call from several threads.
    """

    def __init__(self, num_inputs: int = 2, queue_size: int = 10, slop: float = 0.1,
                 max_bytes: Optional[int] = None,
                 size_of: Optional[Callable[[Any], int]] = None):
        """
        Create a pairer.

        :param num_inputs: number of inputs (topics), at least 2.
        :param queue_size: messages kept per input while waiting, >= 1.
        :param slop: seconds; a set matches if ``max - min < slop``.
        :param max_bytes: bound on the bytes queued over all inputs (None:
            no bound); needs ``size_of``.
        :param size_of: the size of a message in bytes.
        """
        num_inputs = _as_int(num_inputs, "num_inputs")
        if num_inputs < 2:
            raise ValueError("num_inputs must be >= 2, got %d" % num_inputs)
        queue_size = _as_int(queue_size, "queue_size")
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1, got %d" % queue_size)
        self.num_inputs = num_inputs
        self.queue_size = queue_size
        self.slop_ns = _slop_to_ns(slop)
        self.slop = float(slop)
        self._lock = threading.Lock()
        self._queues: List[dict] = [{} for _ in range(num_inputs)]
        self._dropped = [0] * num_inputs
        self._matched = 0
        if max_bytes is not None and (size_of is None or max_bytes < 1):
            raise ValueError("max_bytes needs size_of and must be >= 1, got "
                             "%r" % (max_bytes,))
        self.max_bytes = max_bytes
        self._size_of = size_of
        self._sizes: List[dict] = [{} for _ in range(num_inputs)]
        self._bytes = 0
        self.dropped_for_memory = 0

    @property
    def queued_bytes(self) -> int:
        """Return the bytes queued over all inputs (0 without ``size_of``)."""
        with self._lock:
            return self._bytes

    @property
    def dropped(self) -> Tuple[int, ...]:
        """Return per input the messages that left their queue unmatched."""
        with self._lock:
            return tuple(self._dropped)

    @property
    def matched(self) -> int:
        """Return the number of sets produced."""
        with self._lock:
            return self._matched

    def pending(self) -> Tuple[int, ...]:
        """Return the number of messages waiting in each input's queue."""
        with self._lock:
            return tuple(len(q) for q in self._queues)

    def reset(self, clear_counters: bool = True) -> None:
        """Discard all queued messages (not counted as dropped); zero the counters."""
        with self._lock:
            for queue, sizes in zip(self._queues, self._sizes):
                queue.clear()
                sizes.clear()
            self._bytes = 0
            if clear_counters:
                self._dropped = [0] * self.num_inputs
                self._matched = 0

    def add(self, index: int, stamp_ns: int, msg: Any) -> Optional[tuple]:
        """
        Queue a message of input ``index`` stamped ``stamp_ns`` (integer ns).

        Return the matched messages in input order if this arrival completes
        a set, else None.
        """
        index = _as_int(index, "index")
        if not 0 <= index < self.num_inputs:
            raise ValueError(
                "index must be in [0, %d), got %d" % (self.num_inputs, index))
        stamp_ns = _as_int(stamp_ns, "stamp_ns")
        with self._lock:
            return self._add_locked(index, stamp_ns, msg)

    def _remove(self, index: int, stamp_ns: int) -> Any:
        self._bytes -= self._sizes[index].pop(stamp_ns, 0)
        return self._queues[index].pop(stamp_ns)

    def _add_locked(self, index: int, stamp_ns: int, msg: Any) -> Optional[tuple]:
        queue = self._queues[index]
        if stamp_ns in queue:
            self._dropped[index] += 1  # replaced; keeps its insertion place
            self._bytes -= self._sizes[index].pop(stamp_ns, 0)
        queue[stamp_ns] = msg
        if self._size_of is not None:
            size = int(self._size_of(msg))
            self._sizes[index][stamp_ns] = size
            self._bytes += size
        if len(queue) > self.queue_size:
            oldest = min(queue)
            self._remove(index, oldest)
            self._dropped[index] += 1
            if oldest == stamp_ns:
                return None
        if self.max_bytes is not None and self._evict_for_memory(index, stamp_ns):
            return None
        slop_ns = self.slop_ns
        candidates = []
        for other, other_queue in enumerate(self._queues):
            if other == index:
                continue
            near = [s for s in other_queue if abs(s - stamp_ns) <= slop_ns]
            if not near:
                return None
            near.sort(key=lambda s: abs(s - stamp_ns))
            candidates.append(near)
        for combo in itertools.product(*candidates):
            stamps = list(combo)
            stamps.insert(index, stamp_ns)
            if max(stamps) - min(stamps) < slop_ns:
                self._matched += 1
                return tuple(self._remove(i, s) for i, s in enumerate(stamps))
        return None

    def _evict_for_memory(self, index: int, stamp_ns: int) -> bool:
        """Evict the oldest messages past max_bytes; True if the new one went."""
        gone = False
        while self._bytes > self.max_bytes:
            queued = [(s, i) for i, q in enumerate(self._queues) for s in q]
            if len(queued) <= 1 and not gone and queued == [(stamp_ns, index)]:
                break           # a single message larger than the bound stays
            s, i = min(queued)
            self._remove(i, s)
            self._dropped[i] += 1
            self.dropped_for_memory += 1
            gone = gone or (i, s) == (index, stamp_ns)
        return gone
