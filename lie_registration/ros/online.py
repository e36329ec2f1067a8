"""
The registration node on a bag, in-process: replay through DDS, collect.

``replay_through_node(bag, config)`` starts a RegistrationNode and a
BagReplayer in one process and context, replays the bag's clouds into the
node through DDS and collects every output with its latency; the demo and
the tests of online-versus-offline equality use it.
"""

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile

from lie_registration.ros.replay import BagReplayer, ReplayStats
from lie_registration.rosmsg.bags import BagError, open_reader


@dataclass
class OnlineOutput:
    """One pair's outputs as the node published them."""

    stamp_ns: int
    transform: Any
    pose: Any = None
    scale: Any = None
    diagnostics: Dict[str, str] = field(default_factory=dict)
    received: float = 0.0             # time.monotonic() of the transform

    def estimate(self):
        """Return the SimilarityEstimate the messages carry."""
        from lie_registration.rosmsg import messages
        return messages.estimate_from_messages(self.transform, self.scale,
                                               self.pose)


@dataclass
class OnlineRun:
    """What ``replay_through_node`` collected."""

    outputs: List[OnlineOutput]
    errors: List[Dict[str, str]]      # values of ERROR diagnostics
    diagnostic_stamps: List[int]      # header stamps (node clock), ns
    replay: ReplayStats


def node_parameters(config) -> list:
    """Return rclpy Parameters that give RegistrationNode ``config``."""
    from rclpy.parameter import Parameter

    from lie_registration.registration.parameters import ros_value
    return [Parameter(name, value=list(value) if isinstance(value, list)
                      else ros_value(value))
            for name, value in config.flat().items()]


def replay_through_node(bag, config, *, rate: float = 1.0,
                        clock_hz: Optional[float] = None,
                        use_sim_time: bool = False,
                        expected: Optional[int] = None,
                        idle_timeout: float = 5.0, timeout: float = 120.0,
                        source_topic: Optional[str] = None,
                        target_topic: Optional[str] = None,
                        topic: Optional[str] = None,
                        context=None) -> OnlineRun:
    """
    Run RegistrationNode on ``bag`` through DDS, in this process.

    The node gets every ``config`` value as a parameter (and
    ``use_sim_time``); its cloud topics are remapped to the bag's, chosen
    by the rule of lie_registration.rosmsg.bags.select_cloud_topics.  The bag is
    replayed at ``rate`` (with /clock at ``clock_hz`` if given) once the
    node subscribes; collection ends when ``expected`` pairs have come
    out, or ``idle_timeout`` s after the replay with no new output, or at
    ``timeout``.  A context is created (and shut down) unless given.

    Outputs are matched by the transform's header stamp (the source
    stamp), diagnostics by their ``source_stamp_ns`` value (or, from a
    node that does not report it, by order: the node's worker publishes
    a pair's transform and then its diagnostics).  Only the pairs'
    diagnostics count as outputs or errors: the steady status (ERROR
    while the last pair failed) repeats a pair's error, not a new one.
    The collection waits for the node's warm-up (compiling the kernels
    into an empty cache takes 15-25 s) within ``timeout``.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import (PoseWithCovarianceStamped,
                                   TransformStamped, Vector3Stamped)
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from lie_registration.rosmsg.bags import bag_topics, select_cloud_topics
    from lie_registration.rosmsg import messages
    from lie_registration.rosmsg.session import DIAGNOSTIC_NAME
    from lie_registration.ros.registration_node import RegistrationNode
    from lie_registration.rosmsg.sync import stamp_to_ns

    reader = open_reader(bag)
    try:
        topics = bag_topics(reader)
    finally:
        reader.close()
    selected = select_cloud_topics(topics, config.node.mode,
                                   source_topic=source_topic,
                                   target_topic=target_topic, topic=topic,
                                   bag=str(bag))
    inputs = (("source/points", "target/points")
              if config.node.mode == "pair" else ("points",))
    remaps = []
    for name, actual in zip(inputs, selected):
        remaps += ["-r", f"{name}:={actual}"]
    own = context is None
    if own:
        context = rclpy.Context()
        rclpy.init(context=context)
    lock = threading.Lock()
    got: Dict[str, List] = {"transform": [], "pose": {}, "scale": {},
                            "diag": [], "errors": [], "diag_stamps": []}
    executor = node = collector = replayer = thread = None
    try:
        params = node_parameters(config)
        params.append(Parameter("use_sim_time", value=use_sim_time))
        node = RegistrationNode(context=context, parameter_overrides=params,
                                cli_args=["--ros-args"] + remaps)
        collector = Node("registration_collector", context=context)
        out = "/registration_node/"

        def on_transform(msg):
            with lock:
                got["transform"].append((msg, time.monotonic()))

        def keyed(key):
            def store(msg):
                with lock:
                    got[key][stamp_to_ns(msg.header.stamp)] = msg
            return store

        def on_diag(msg):
            with lock:
                got["diag_stamps"].append(stamp_to_ns(msg.header.stamp))
                if msg.status[0].name != DIAGNOSTIC_NAME:
                    return      # the steady status, not a pair's outcome
                if messages.status_level(msg) == messages.ERROR:
                    got["errors"].append(messages.status_values(msg))
                else:
                    got["diag"].append(messages.status_values(msg))

        depth = QoSProfile(depth=1000)
        collector.create_subscription(TransformStamped, out + "transform",
                                      on_transform, depth)
        collector.create_subscription(PoseWithCovarianceStamped,
                                      out + "pose", keyed("pose"), depth)
        collector.create_subscription(Vector3Stamped, out + "scale",
                                      keyed("scale"), depth)
        collector.create_subscription(DiagnosticArray, "/diagnostics",
                                      on_diag, depth)
        replayer = BagReplayer(bag, context=context, rate=rate,
                               clock_hz=clock_hz, topics=list(selected))
        executor = MultiThreadedExecutor(num_threads=3, context=context)
        for n in (node, collector):
            executor.add_node(n)
        thread = threading.Thread(target=executor.spin, daemon=True,
                                  name="replay_executor")
        thread.start()
        if not replayer.wait_for_subscribers(timeout=10.0):
            raise BagError(f"the node did not subscribe to "
                           f"{', '.join(selected)} within 10 s")
        end = time.monotonic() + timeout
        # The idle clock must not run while the worker still compiles.
        if not node.wait_ready(timeout=timeout):
            raise BagError(f"the node did not warm up within {timeout:g} s")
        stats = replayer.play()
        last_count, last_change = -1, time.monotonic()
        while time.monotonic() < end:
            with lock:
                count = len(got["transform"]) + len(got["errors"])
            if expected is not None and count >= expected:
                break
            if count != last_count:
                last_count, last_change = count, time.monotonic()
            elif time.monotonic() - last_change > idle_timeout:
                break
            time.sleep(0.02)
        tail = time.monotonic() + 2.0   # pose, scale, diagnostics follow
        while time.monotonic() < tail:
            with lock:
                stamps = [stamp_to_ns(tf.header.stamp)
                          for tf, _ in got["transform"]]
                if (len(got["diag"]) >= len(stamps)
                        and all(s in got["pose"] and s in got["scale"]
                                for s in stamps)):
                    break
            time.sleep(0.02)
        with lock:
            by_stamp = {int(d["source_stamp_ns"]): d for d in got["diag"]
                        if "source_stamp_ns" in d}
            outputs = []
            for k, (tf, arrival) in enumerate(got["transform"]):
                stamp = stamp_to_ns(tf.header.stamp)
                diag = by_stamp.get(stamp) if by_stamp else (
                    got["diag"][k] if k < len(got["diag"]) else None)
                outputs.append(OnlineOutput(
                    stamp, tf, got["pose"].get(stamp),
                    got["scale"].get(stamp), diag or {}, arrival))
            run = OnlineRun(sorted(outputs, key=lambda o: o.stamp_ns),
                            list(got["errors"]), list(got["diag_stamps"]),
                            stats)
        return run
    finally:
        if executor is not None:
            executor.shutdown()
        if thread is not None:
            thread.join(timeout=10)
        if replayer is not None:
            replayer.destroy()
        for n in (node, collector):
            if n is not None:
                n.destroy_node()
        if own:
            context.try_shutdown()
