"""
ApproximateTimePairer against a brute-force model of message_filters.

``ModelSync`` restates the rules of message_filters' Python
ApproximateTimeSynchronizer (ros2/message_filters, jazzy,
src/message_filters/__init__.py; summarised in the sync module docstring)
as a search over every combination; hypothesis draws arrivals and the
implementation must give the same sets, counters and queue sizes.
"""

import itertools

from hypothesis import given, settings
from hypothesis import strategies as st
from lie_registration.rosmsg.sync import ApproximateTimePairer
from rosmsg.test_sync import MS


class ModelSync:
    """
    Brute-force restatement of the message_filters approximate-time rules.

    Queues are lists of [stamp, msg] in insertion order.  On an arrival,
    every combination of one queued message per other input is examined;
    the valid ones (each stamp within slop of the new one, spread < slop)
    are ranked by (distance to the new stamp, insertion position) per other
    input, lowest input first, and the best one is taken.
    """

    def __init__(self, num_inputs, queue_size, slop_ns):
        self.queues = [[] for _ in range(num_inputs)]
        self.queue_size = queue_size
        self.slop_ns = slop_ns
        self.dropped = [0] * num_inputs
        self.matched = 0

    def add(self, index, stamp, msg):
        queue = self.queues[index]
        for entry in queue:
            if entry[0] == stamp:
                entry[1] = msg
                self.dropped[index] += 1
                break
        else:
            queue.append([stamp, msg])
        if len(queue) > self.queue_size:
            smallest = min(queue, key=lambda e: e[0])
            queue.remove(smallest)
            self.dropped[index] += 1
        if not any(e[0] == stamp for e in queue):
            return None
        others = [j for j in range(len(self.queues)) if j != index]
        best_key, best = None, None
        for positions in itertools.product(*[range(len(self.queues[j])) for j in others]):
            stamps = {index: stamp}
            key = []
            for j, pos in zip(others, positions):
                s = self.queues[j][pos][0]
                stamps[j] = s
                key.append((abs(s - stamp), pos))
            values = list(stamps.values())
            if any(abs(v - stamp) > self.slop_ns for v in values):
                continue
            if max(values) - min(values) >= self.slop_ns:
                continue
            if best_key is None or tuple(key) < best_key:
                best_key, best = tuple(key), stamps
        if best is None:
            return None
        out = []
        for j in range(len(self.queues)):
            entry = next(e for e in self.queues[j] if e[0] == best[j])
            self.queues[j].remove(entry)
            out.append(entry[1])
        self.matched += 1
        return tuple(out)

    def pending(self):
        return tuple(len(q) for q in self.queues)


@st.composite
def scenarios(draw):
    """Draw an input count, queue size, slop (ms) and an arrival sequence."""
    num_inputs = draw(st.integers(2, 3))
    queue_size = draw(st.integers(1, 4))
    slop_ms = draw(st.integers(0, 6))
    arrivals = draw(st.lists(
        st.tuples(st.integers(0, num_inputs - 1), st.integers(0, 20)),
        min_size=1, max_size=40))
    return num_inputs, queue_size, slop_ms, arrivals


@settings(max_examples=400, deadline=None)
@given(scenarios())
def test_matches_brute_force_model(scenario):
    """Random arrivals: same sets, same counters, same queue sizes as the model."""
    num_inputs, queue_size, slop_ms, arrivals = scenario
    pairer = ApproximateTimePairer(num_inputs, queue_size, slop=slop_ms / 1000.0)
    model = ModelSync(num_inputs, queue_size, slop_ms * MS)
    for k, (index, t_ms) in enumerate(arrivals):
        msg = (index, t_ms, k)
        assert pairer.add(index, t_ms * MS, msg) == model.add(index, t_ms * MS, msg)
        assert pairer.pending() == model.pending()
    assert pairer.dropped == tuple(model.dropped)
    assert pairer.matched == model.matched


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1), st.integers(0, 10 ** 10)), max_size=60),
       st.integers(1, 5), st.integers(0, 3 * 10 ** 9))
def test_matches_model_on_nanosecond_stamps(arrivals, queue_size, slop_ns):
    """Wide ns-resolution stamps and slops, two inputs, against the model."""
    pairer = ApproximateTimePairer(2, queue_size, slop=slop_ns / 1e9)
    model = ModelSync(2, queue_size, pairer.slop_ns)
    for k, (index, stamp) in enumerate(arrivals):
        got = pairer.add(index, stamp, k)
        assert got == model.add(index, stamp, k)
        if got is not None:
            assert abs(stamp - arrivals[got[1 - index]][1]) < pairer.slop_ns
    assert pairer.dropped == tuple(model.dropped)
