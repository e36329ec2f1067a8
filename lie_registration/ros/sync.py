"""
Pair messages from several topics by header stamp, without message_filters.

message_filters is not available as a wheel, so this module re-implements
the behaviour of its Python ``ApproximateTimeSynchronizer`` (ROS 2 Jazzy,
ros2/message_filters branch ``jazzy`` at d3eecd6e,
``src/message_filters/__init__.py``, last changed in 360fd3b8; the
``rolling`` branch at 361e42c7 has the same algorithm).  Nothing here
imports rclpy; the node feeds messages in through :func:`make_pair_callback`.

Approximate-time semantics (what :class:`ApproximateTimePairer` does)
---------------------------------------------------------------------
Stamps are integer nanoseconds (``sec * 10**9 + nanosec``); the slop is
converted as ``rclpy.duration.Duration(seconds=slop)`` does it,
``int(slop * 10**9)`` (truncation).

1. Each input has a queue that maps stamp -> message and keeps insertion
   order.  A message whose stamp is already in its queue *replaces* the
   queued one, which keeps its place in that order (a Python dict).
2. If the queue now holds more than ``queue_size`` messages, the one with
   the **smallest stamp** is evicted (not the oldest arrival).  That can be
   the message that just arrived; it then cannot match.
3. Matching is tried only on an arrival, and only for sets that contain
   the new message.  In every other queue, the candidates are the stamps
   ``s`` with ``|s - t_new| <= slop`` (non-strict), sorted by
   ``|s - t_new|``; equal distances keep queue insertion order (stable
   sort).  If some queue has no candidate, there is no match.
4. The candidate combinations are tried in ``itertools.product`` order
   (the lowest-numbered other input varies slowest) and the **first** one
   whose spread satisfies ``max - min < slop`` (**strict**) wins.  That is
   not necessarily the set with the smallest spread.
5. Only the messages of the winning set are removed from their queues;
   older unmatched messages stay until they are evicted or matched later.
   At most one set is produced per arrival.

Consequences: since the spread of a set is at least each distance to the
new stamp, the non-strict candidate test of step 3 never decides anything;
the effective rule is ``max - min < slop``.  For two inputs a message pairs
with the closest queued stamp of the other input if it is strictly closer
than ``slop``.  With ``slop == 0`` nothing ever matches, not even equal
stamps (the reference behaves the same way).

Headerless messages (no ``header.stamp``): message_filters drops them with
a warning unless ``allow_headerless=True``, in which case it stamps them
with the current time of an unattached ``ROSClock`` (system time).  The
adapter does the same with ``time.time_ns``.

Deliberate differences from the reference (none changes which sets match):

* The caller's callback runs after the lock is released (the reference
  calls it while holding the lock, and an exception in the callback leaves
  that lock held for good).
* A stamp that cannot be read (negative, not a time) is rejected and
  counted by the adapter instead of raising out of the subscription
  callback; ``Time.from_msg`` would raise ``ValueError`` there.
* Counters for diagnostics: messages dropped per input (evicted or
  replaced by a duplicate stamp) and sets matched.

message_filters is not used even where it is importable: the behaviour
would be the same, without the counters.

:class:`SequentialPairer` is the node's sequential mode: one topic, each
message paired with the one before it.
"""

import itertools
import math
import operator
import threading
import time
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

    def __init__(self, num_inputs: int = 2, queue_size: int = 10, slop: float = 0.1):
        """
        Create a pairer.

        :param num_inputs: number of inputs (topics), at least 2.
        :param queue_size: messages kept per input while waiting, >= 1.
        :param slop: seconds; a set matches if ``max - min < slop``.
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
            for queue in self._queues:
                queue.clear()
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

    def _add_locked(self, index: int, stamp_ns: int, msg: Any) -> Optional[tuple]:
        queue = self._queues[index]
        if stamp_ns in queue:
            self._dropped[index] += 1  # replaced; keeps its insertion place
        queue[stamp_ns] = msg
        if len(queue) > self.queue_size:
            oldest = min(queue)
            del queue[oldest]
            self._dropped[index] += 1
            if oldest == stamp_ns:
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
                return tuple(q.pop(s) for q, s in zip(self._queues, stamps))
        return None


class SequentialPairer:
    """
    Pair each message of one input with the message before it.

    ``add`` returns ``(previous, current)``.  A message stamped earlier than
    the last accepted one is dropped and counted; an equal stamp is paired.
    Safe to call from several threads.
    """

    def __init__(self):
        """Create a pairer that has seen nothing."""
        self._lock = threading.Lock()
        self._last: Optional[Tuple[int, Any]] = None
        self._dropped = 0
        self._matched = 0

    @property
    def dropped(self) -> int:
        """Return the number of out-of-order messages dropped."""
        with self._lock:
            return self._dropped

    @property
    def matched(self) -> int:
        """Return the number of pairs produced."""
        with self._lock:
            return self._matched

    def reset(self, clear_counters: bool = True) -> None:
        """Forget the previous message; zero the counters."""
        with self._lock:
            self._last = None
            if clear_counters:
                self._dropped = 0
                self._matched = 0

    def add(self, stamp_ns: int, msg: Any) -> Optional[tuple]:
        """Return ``(previous, msg)``, or None for the first or an out-of-order message."""
        stamp_ns = _as_int(stamp_ns, "stamp_ns")
        with self._lock:
            last = self._last
            if last is not None and stamp_ns < last[0]:
                self._dropped += 1
                return None
            self._last = (stamp_ns, msg)
            if last is None:
                return None
            self._matched += 1
            return (last[1], msg)


class StampedCallback:
    """
    Subscription callback: read ``msg.header.stamp``, feed a pairer.

    Calls ``callback(*msgs)`` when the pairer returns a set.  Messages
    without a usable stamp are counted in ``rejected`` and passed to
    ``on_reject(msg, error)`` if given; with ``allow_headerless`` a message
    without a header is stamped with ``now_ns()`` instead.
    """

    def __init__(self, add: Callable[[int, Any], Optional[tuple]],
                 callback: Callable[..., Any], *, allow_headerless: bool = False,
                 now_ns: Callable[[], int] = time.time_ns,
                 on_reject: Optional[Callable[[Any, ValueError], Any]] = None):
        """Wrap ``add(stamp_ns, msg) -> Optional[tuple]`` of a pairer."""
        self._add = add
        self._callback = callback
        self._allow_headerless = allow_headerless
        self._now_ns = now_ns
        self._on_reject = on_reject
        self._lock = threading.Lock()
        self._rejected = 0

    @property
    def rejected(self) -> int:
        """Return the number of messages refused for want of a usable stamp."""
        with self._lock:
            return self._rejected

    def __call__(self, msg: Any) -> None:
        """Handle one message."""
        header = getattr(msg, "header", None)
        try:
            if header is None or not hasattr(header, "stamp"):
                if not self._allow_headerless:
                    raise ValueError(
                        "message has no header.stamp (allow_headerless is off)")
                stamp_ns = self._now_ns()
            else:
                stamp_ns = stamp_to_ns(header.stamp)
        except ValueError as error:
            with self._lock:
                self._rejected += 1
            if self._on_reject is not None:
                self._on_reject(msg, error)
            return
        msgs = self._add(stamp_ns, msg)
        if msgs is not None:
            self._callback(*msgs)


def make_pair_callback(pairer: ApproximateTimePairer, index: int,
                       callback: Callable[..., Any], **options) -> StampedCallback:
    """
    Return a subscription callback for input ``index`` of ``pairer``.

    ``callback(*msgs)`` receives the matched messages in input order.
    ``options``: ``allow_headerless``, ``now_ns``, ``on_reject`` (see
    :class:`StampedCallback`).
    """
    index = _as_int(index, "index")
    if not 0 <= index < pairer.num_inputs:
        raise ValueError("index must be in [0, %d), got %d" % (pairer.num_inputs, index))

    def add(stamp_ns, msg):
        return pairer.add(index, stamp_ns, msg)

    return StampedCallback(add, callback, **options)


def make_sequential_callback(pairer: SequentialPairer, callback: Callable[..., Any],
                             **options) -> StampedCallback:
    """Return a subscription callback that calls ``callback(previous, current)``."""
    return StampedCallback(pairer.add, callback, **options)
