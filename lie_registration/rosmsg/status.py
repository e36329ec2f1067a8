"""
The node's steady status: one DiagnosticArray per period, with counters.

Per-pair diagnostics say how each pair went; a node that receives nothing,
or clouds whose stamps never pair, would otherwise say nothing at all.
``StatusReport(session, inputs)`` is called once per
``node.diagnostics_period`` (1 s by default) and returns a status named
``registration_node: status`` whose values are the session's counters
(every one since start) plus what happened in the last period, and whose
level says what a user should look at:

* OK: pairs registered in the period, or nothing arrived yet on any input
  ("waiting for clouds on ...");
* WARN: clouds arrive on one input only ("no clouds on target/points"),
  or on both but no pair formed ("stamps never matched": the last stamps
  and their gap against ``node.slop``), or clouds were dropped in the
  period (unpaired, for memory, by the worker), or the last pair was WARN,
  or an endpoint on one of the node's topics has incompatible QoS (named
  with the policy and the parameter that fixes it, rosmsg/qos_events.py);
* ERROR: the last pair of the period failed (its reason).

Nothing here imports rclpy.
"""

from typing import Dict, Optional, Sequence, Tuple

from lie_registration.rosmsg import messages

STATUS_NAME = "registration_node: status"
# Counters whose growth within a period makes the status WARN.
DROP_COUNTERS = ("clouds_unpaired_dropped", "clouds_dropped_for_memory",
                 "pairs_dropped_by_worker", "clouds_out_of_order")


class StatusReport:
    """Build the steady status of a RegistrationSession (see module doc)."""

    def __init__(self, session, inputs: Sequence[str], qos=None):
        """
        Watch ``session``; ``inputs`` names its input topics in order.

        ``qos`` is the node's QosEvents, if it records any.
        """
        self.session = session
        self.inputs = tuple(inputs)
        self.qos = qos
        self._before = dict(session.counters())
        self._received_before = list(session.received)
        self._last_pair: Optional[Tuple[int, Tuple[str, ...]]] = None

    def pair_done(self, outcome) -> None:
        """Remember the level and reasons of the latest pair."""
        self._last_pair = (outcome.level, tuple(outcome.reasons))

    def assess(self) -> Tuple[int, str, Dict[str, str]]:
        """Return (level, message, values) for the period just ended."""
        s = self.session
        now = dict(s.counters())
        delta = {k: int(now[k]) - int(self._before.get(k, 0)) for k in now}
        got = [a - b for a, b in zip(s.received, self._received_before)]
        self._before, self._received_before = now, list(s.received)
        values = dict(now)
        values.update({f"{k}_in_period": str(v) for k, v in delta.items()
                       if k in DROP_COUNTERS + ("pairs_registered",
                                                "pairs_failed")})
        pending = s.pairer.pending()
        values["clouds_waiting"] = " ".join(
            f"{name}={n}" for name, n in zip(self.inputs, pending))
        values["queued_megabytes"] = f"{s.pairer.queued_bytes / 1e6:.2f}"
        for name, stamp in zip(self.inputs, s.last_stamp):
            values[f"last_stamp_ns {name}"] = "none" if stamp is None \
                else str(stamp)
        level, text = messages.OK, "registering"
        pairs = delta["pairs_registered"] + delta["pairs_failed"]
        if not sum(s.received):
            text = "waiting for clouds on " + ", ".join(self.inputs)
        elif len(self.inputs) == 2 and pairs == 0 and any(got):
            level, text = messages.WARN, self._why_unpaired(got, values)
        drops = [f"{delta[k]} {k.replace('_', ' ')}" for k in DROP_COUNTERS
                 if delta.get(k, 0) > 0]
        if drops:
            level = max(level, messages.WARN)
            text += "; " + ", ".join(drops) + " in the last period"
        if self._last_pair is not None and pairs:
            last_level, reasons = self._last_pair
            if last_level > level:
                level = last_level
            if last_level != messages.OK and reasons:
                text += "; last pair: " + "; ".join(reasons)
        if self.qos is not None:
            values.update(self.qos.values())
            problems = self.qos.problems(
                [name for name, n in zip(self.inputs, got) if n == 0])
            self.qos.tick()
            if problems:
                level = max(level, messages.WARN)
                text += "; " + "; ".join(problems)
        return level, text, values

    def _why_unpaired(self, got, values) -> str:
        s = self.session
        never = [name for name, st in zip(self.inputs, s.last_stamp)
                 if st is None]
        if never:
            return ("no clouds on " + ", ".join(never) + " yet (is it "
                    "remapped to the right topic?)")
        gap = abs(s.last_stamp[0] - s.last_stamp[1]) * 1e-9
        values["stamp_gap_s"] = f"{gap:.6g}"
        return (f"clouds arrive but no pair formed: stamps never matched "
                f"(last stamps differ by {gap:.6g} s; node.slop is "
                f"{s.config.node.slop:g} s)")

    def message(self, stamp_ns: int, hardware_id: str = ""):
        """Return the DiagnosticArray of the period just ended."""
        level, text, values = self.assess()
        return messages.diagnostic_array(
            self.session.types, stamp_ns, STATUS_NAME, level, text, values,
            hardware_id)
