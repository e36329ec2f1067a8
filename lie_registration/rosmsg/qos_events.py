"""
Incompatible-QoS events: counted per topic, named in the node's status.

DDS matches a publisher and a subscription only when what the publisher
offers satisfies what the subscription requests (reliable satisfies best
effort, transient local satisfies volatile, not the other way round).
When a new endpoint on one of the node's topics does not, the middleware
raises an incompatible-QoS event on the node's side (rclpy's
``incompatible_qos`` event callbacks, wired in ros/qos.py) and no message
ever flows between the two.  ``QosEvents`` records each event (topic,
whether the node's endpoint is the subscription or the publisher, the
last policy that did not match, the total count) and says in one line
per topic what is wrong and which ``qos_overrides`` parameter fixes it.

Nothing here imports rclpy: the node's status (rosmsg/status.py) and the
disparity node read it.
"""

from dataclasses import dataclass
from typing import Dict, List, Sequence

# Policies a ``qos_overrides.<topic>.<kind>.<policy>`` parameter can set
# (ros/qos.py declares these for every topic of the nodes).
OVERRIDABLE = ("reliability", "durability", "history", "depth")
# How many status periods a publisher's incompatibility stays WARN after
# its last event (a subscription's stays WARN while nothing arrives).
WARN_PERIODS = 10


@dataclass
class Incompatibility:
    """The events of one of the node's endpoints."""

    topic: str
    kind: str                   # "subscription" or "publisher": the node's
    policy: str                 # the last policy that did not match
    count: int = 0              # incompatible endpoints seen so far
    period: int = 0             # status period of the last event

    def text(self) -> str:
        """Say what is wrong and how to fix it, in one line."""
        policy = self.policy.lower()
        if self.kind == "subscription":
            head = (f"incompatible QoS on {self.topic}: {self.count} "
                    f"publisher(s) offer a {self.policy} this subscription "
                    f"does not accept; nothing is received from them")
        else:
            head = (f"incompatible QoS on {self.topic}: {self.count} "
                    f"subscriber(s) request a {self.policy} this publisher "
                    f"does not offer; they receive nothing")
        if policy in OVERRIDABLE:
            head += (f" (set qos_overrides.{self.topic}.{self.kind}."
                     f"{policy} to match)")
        return head


class QosEvents:
    """Incompatible-QoS events of one node (see module doc)."""

    def __init__(self):
        """Start with no events, in status period 0."""
        self._found: Dict[tuple, Incompatibility] = {}
        self.period = 0

    def add(self, topic: str, kind: str, policy: str, total: int) -> str:
        """
        Record an event; return its one-line text (for the log).

        ``kind`` is the node's endpoint ("subscription" or "publisher"),
        ``total`` the middleware's count of incompatible endpoints so far.
        """
        if kind not in ("subscription", "publisher"):
            raise ValueError(f"kind must be subscription or publisher, got "
                             f"{kind!r}")
        item = self._found.setdefault((topic, kind),
                                      Incompatibility(topic, kind, policy))
        item.policy = policy
        item.count = max(item.count + 1, int(total))
        item.period = self.period
        return item.text()

    def tick(self) -> None:
        """Start the next status period."""
        self.period += 1

    def total(self) -> int:
        """Return the number of incompatible endpoints seen so far."""
        return sum(item.count for item in self._found.values())

    def values(self) -> Dict[str, str]:
        """Return diagnostic values: one per topic, and the total."""
        out = {"qos_incompatible": str(self.total())}
        for item in self._found.values():
            out[f"qos_incompatible {item.topic} ({item.kind})"] = (
                f"{item.policy} x{item.count}")
        return out

    def problems(self, silent_inputs: Sequence[str] = ()) -> List[str]:
        """
        Return the texts that make the status WARN now.

        A subscription's incompatibility counts while its topic is among
        ``silent_inputs`` (nothing arrived in the period) or its event is
        from this period; a publisher's for WARN_PERIODS periods.
        """
        out = []
        for item in self._found.values():
            age = self.period - item.period
            if item.kind == "subscription":
                live = age == 0 or item.topic in silent_inputs
            else:
                live = age < WARN_PERIODS
            if live:
                out.append(item.text())
        return out
