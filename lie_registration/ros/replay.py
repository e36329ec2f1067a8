"""
Replay a rosbag2 bag onto live topics, with /clock, as ``ros2 bag play``.

The ``bag_replay`` command (docs/cli.md) reads the bag with rosbags and
publishes the recorded CDR bytes unchanged on the bag's schedule: a message
received at ``t`` goes out at wall time ``start + (t - t_first) / rate``.
``--clock`` ticks bag time on /clock, sending ``t_first`` before the first
message, so ``use_sim_time`` nodes follow it.  Each topic gets reliable,
volatile, keep-last QoS unless all its recorded publishers offered best-effort
or transient-local (as ros2 bag play adapts).  Beyond ros2 bag play:
``--wait-for-subscribers`` and ``--delay`` before playing, and
``--wait-for-all-acked`` at the end so the last messages are not lost.
ros/online.py's ``replay_through_node`` plays a bag into an in-process node
with this class.
"""

import argparse
import importlib
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                       ReliabilityPolicy)

from lie_registration.rosmsg.bags import BagError, iter_raw, open_reader

NS = 1_000_000_000


DEFAULT_CLOCK_HZ = 100.0


def message_class(msgtype: str):
    """Return the rclpy class of ``pkg/msg/Name`` (ImportError if absent)."""
    package, _, name = msgtype.partition("/")
    kind, _, name = name.rpartition("/")
    module = importlib.import_module(f"{package}.{kind or 'msg'}")
    try:
        return getattr(module, name)
    except AttributeError:
        raise ImportError(f"{package}.{kind or 'msg'} has no {name}") from None


def _recorded_qos(connections, depth: int) -> QoSProfile:
    """Return the QoS to offer: the default, adapted to what was recorded."""
    from rosbags.interfaces import QosDurability, QosReliability

    profiles = [q for c in connections
                for q in getattr(c.ext, "offered_qos_profiles", None) or ()]
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    if profiles:
        if all(p.reliability == QosReliability.BEST_EFFORT
               for p in profiles):
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        if all(p.durability == QosDurability.TRANSIENT_LOCAL
               for p in profiles):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


@dataclass
class ReplayStats:
    """What one ``play`` did."""

    messages: int = 0
    per_topic: Dict[str, int] = field(default_factory=dict)
    clock_ticks: int = 0
    loops: int = 0
    seconds: float = 0.0
    first_ns: Optional[int] = None
    last_ns: Optional[int] = None
    stopped: bool = False


class BagReplayer:
    """
    Publish a bag's messages on the bag's schedule (see the module doc).

    Creates its own rclpy node (``node_name``) in ``context``; nothing
    needs to spin it.  ``play`` blocks the calling thread until the bag
    is played (forever with ``loop``) or ``stop`` is set.
    """

    def __init__(self, bag, *, context=None, rate: float = 1.0,
                 clock_hz: Optional[float] = None, loop: bool = False,
                 topics: Optional[Sequence[str]] = None,
                 node_name: str = "bag_replay", qos_depth: int = 10):
        """
        Open the bag, pick the topics and create the publishers.

        Raises BagError for an unreadable bag, unknown ``topics`` or a
        bag with nothing to play, and ValueError for a bad rate.
        """
        if not (rate > 0 and rate < float("inf")):
            raise ValueError(f"rate must be a finite number > 0, got {rate!r}")
        if clock_hz is not None and not (0 < clock_hz < float("inf")):
            raise ValueError(f"clock rate must be a finite number of Hz > 0,"
                             f" got {clock_hz!r}")
        self.bag = bag
        self.rate = float(rate)
        self.clock_hz = clock_hz
        self.loop = loop
        reader = open_reader(bag)
        try:
            connections = list(reader.connections)
        finally:
            reader.close()
        recorded = sorted({c.topic for c in connections})
        if topics:
            unknown = sorted(set(topics) - set(recorded))
            if unknown:
                raise BagError(f"{bag}: no topic {', '.join(unknown)} in the "
                               f"bag (topics: {', '.join(recorded)})")
            wanted = set(topics)
        else:
            wanted = set(recorded)
        self.node = Node(node_name, context=context)
        self.skipped: Dict[str, str] = {}
        self._pubs: Dict[str, Any] = {}
        for topic in sorted(wanted):
            conns = [c for c in connections if c.topic == topic]
            msgtype = conns[0].msgtype
            try:
                cls = message_class(msgtype)
            except ImportError as err:
                self.skipped[topic] = f"{msgtype} is not importable ({err})"
                self.node.get_logger().warning(
                    f"skipping {topic}: {self.skipped[topic]}")
                continue
            self._pubs[topic] = self.node.create_publisher(
                cls, topic, _recorded_qos(conns, qos_depth))
        if not self._pubs:
            self.node.destroy_node()
            raise BagError(f"{bag}: nothing to play (topics: "
                           f"{', '.join(sorted(wanted)) or 'none'}"
                           f"{'; skipped: ' if self.skipped else ''}"
                           f"{', '.join(self.skipped)})")
        self.topics = tuple(sorted(self._pubs))
        self._clock_pub = None
        if clock_hz is not None:
            from rosgraph_msgs.msg import Clock
            self._clock_cls = Clock
            self._clock_pub = self.node.create_publisher(
                Clock, "/clock", QoSProfile(depth=10))

    def wait_for_subscribers(self, topics: Optional[Sequence[str]] = None,
                             timeout: float = 10.0) -> bool:
        """Wait until each of ``topics`` (default: all played) has a subscriber."""
        pubs = [self._pubs[t] for t in (topics or self.topics)
                if t in self._pubs]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in pubs):
                return True
            time.sleep(0.01)
        return all(p.get_subscription_count() > 0 for p in pubs)

    def wait_for_all_acked(self, timeout: float = 5.0) -> bool:
        """
        Wait until reliable subscribers acknowledged everything published.

        As ``ros2 bag play --wait-for-all-acked``: without it the last
        messages can be lost when the process exits right after playing.
        """
        from rclpy.duration import Duration

        end = time.monotonic() + timeout
        ok = True
        for pub in self._pubs.values():
            left = max(0.0, end - time.monotonic())
            ok &= pub.wait_for_all_acked(Duration(nanoseconds=int(left * NS)))
        return ok

    def subscription_counts(self) -> Dict[str, int]:
        """Return the number of subscribers per played topic."""
        return {t: p.get_subscription_count() for t, p in self._pubs.items()}

    # -- playing -----------------------------------------------------------
    def play(self, stop: Optional[threading.Event] = None) -> ReplayStats:
        """Play the bag (loops with ``loop``); return what was published."""
        stop = stop or threading.Event()
        stats = ReplayStats(per_topic=dict.fromkeys(self.topics, 0))
        t_start = time.monotonic()
        while not self._stopped(stop):
            self._play_once(stop, stats)
            stats.loops += 1
            if not self.loop or stats.messages == 0:
                break
        stats.stopped = self._stopped(stop)
        stats.seconds = time.monotonic() - t_start
        return stats

    def _stopped(self, stop: threading.Event) -> bool:
        """Whether to stop: asked to, or the context was shut down (SIGINT)."""
        return stop.is_set() or not self.node.context.ok()

    def _sleep_until(self, when: float, stop: threading.Event) -> bool:
        """Sleep until monotonic ``when``; True if told to stop meanwhile."""
        while True:
            left = when - time.monotonic()
            if self._stopped(stop):
                return True
            if left <= 0:
                return False
            stop.wait(min(left, 0.05))

    def _play_once(self, stop: threading.Event, stats: ReplayStats) -> None:
        reader = open_reader(self.bag)
        try:
            start = first = None
            next_tick = None
            period = None if self.clock_hz is None else 1.0 / self.clock_hz
            for conn, t_ns, raw in iter_raw(reader, list(self._pubs)):
                if self._stopped(stop):
                    return
                if first is None:
                    start, first = time.monotonic(), t_ns
                    if stats.first_ns is None:
                        stats.first_ns = t_ns
                    if period is not None:
                        self._tick(first, stats)
                        next_tick = start + period
                due = start + (t_ns - first) / NS / self.rate
                while period is not None and next_tick <= due:
                    if self._sleep_until(next_tick, stop):
                        return
                    self._tick(first + int(round((next_tick - start)
                                                 * self.rate * NS)), stats)
                    next_tick += period
                if self._sleep_until(due, stop):
                    return
                try:
                    self._pubs[conn.topic].publish(bytes(raw))
                except Exception:
                    if self._stopped(stop):     # shut down meanwhile
                        return
                    raise
                stats.messages += 1
                stats.per_topic[conn.topic] += 1
                stats.last_ns = t_ns
        finally:
            reader.close()

    def _tick(self, bag_ns: int, stats: ReplayStats) -> None:
        from builtin_interfaces.msg import Time
        sec, nanosec = divmod(int(bag_ns), NS)
        try:
            self._clock_pub.publish(self._clock_cls(
                clock=Time(sec=sec, nanosec=nanosec)))
        except Exception:
            if self.node.context.ok():
                raise
            return
        stats.clock_ticks += 1

    def destroy(self) -> None:
        """Destroy the node and its publishers."""
        self.node.destroy_node()


def build_parser() -> argparse.ArgumentParser:
    """Return the bag_replay argument parser."""
    p = argparse.ArgumentParser(
        prog="bag_replay",
        description="Publish a rosbag2 bag's messages on their topics on the "
        "bag's time schedule (receive timestamps), like ros2 bag play, "
        "without rosbag2 (the bag is read with rosbags).")
    p.add_argument("bag", help="rosbag2 directory, or a .db3 / .mcap file")
    p.add_argument("--rate", "-r", type=float, default=1.0,
                   help="playback speed factor (default 1.0)")
    p.add_argument("--clock", nargs="?", type=float, const=DEFAULT_CLOCK_HZ,
                   default=None, metavar="HZ",
                   help="publish /clock (bag time) at HZ per wall second "
                   f"(default {DEFAULT_CLOCK_HZ:g}), for nodes with "
                   "use_sim_time")
    p.add_argument("--loop", "-l", action="store_true",
                   help="start over at the end, until interrupted")
    p.add_argument("--topics", nargs="+", metavar="TOPIC",
                   help="play only these topics (default: all)")
    p.add_argument("--qos-depth", type=int, default=10,
                   help="publisher history depth (default 10)")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="sleep S seconds before playing")
    p.add_argument("--wait-for-subscribers", nargs="?", type=float,
                   const=10.0, default=None, metavar="S",
                   help="before playing, wait up to S seconds (default 10) "
                   "until every played topic has a subscriber")
    p.add_argument("--wait-for-all-acked", type=float, default=5.0,
                   metavar="S", help="at the end, wait up to S seconds "
                   "(default 5) until reliable subscribers acknowledged "
                   "every message")
    return p


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run lie_registration bag_replay``."""
    from rclpy.utilities import remove_ros_args

    argv = sys.argv if args is None else ["bag_replay"] + list(args)
    opts = build_parser().parse_args(remove_ros_args(argv)[1:])
    if opts.qos_depth < 1:
        print("bag_replay: error: --qos-depth must be >= 1", file=sys.stderr)
        return 1
    rclpy.init(args=argv)
    replayer = None
    try:
        replayer = BagReplayer(opts.bag, rate=opts.rate, clock_hz=opts.clock,
                               loop=opts.loop, topics=opts.topics,
                               qos_depth=opts.qos_depth)
        log = replayer.node.get_logger()
        if opts.wait_for_subscribers is not None:
            if not replayer.wait_for_subscribers(
                    timeout=opts.wait_for_subscribers):
                missing = [t for t, n in replayer.subscription_counts()
                           .items() if n == 0]
                log.warning(f"no subscriber on {', '.join(missing)} after "
                            f"{opts.wait_for_subscribers:g} s; playing "
                            f"anyway")
        if opts.delay > 0:
            time.sleep(opts.delay)
        log.info(f"playing {opts.bag} ({len(replayer.topics)} topics) at "
                 f"rate {opts.rate:g}"
                 + (f", /clock at {opts.clock:g} Hz" if opts.clock else ""))
        stats = replayer.play()
        if replayer.node.context.ok():
            if not replayer.wait_for_all_acked(opts.wait_for_all_acked):
                log.warning("not every subscriber acknowledged the last "
                            f"messages within {opts.wait_for_all_acked:g} s")
            log.info(f"done: {stats.messages} messages in "
                     f"{stats.seconds:.2f} s")
        return 0
    except (BagError, ValueError) as err:
        print(f"bag_replay: error: {err}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if replayer is not None:
            replayer.destroy()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
