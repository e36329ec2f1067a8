"""
rosbag2 bags through the registration, offline, without ROS or DDS.

``process_bag`` (the ``lie-registration bag`` command; docs/cli.md) pairs a
bag's PointCloud2 messages by the node's rules, registers every pair with the
node's core (rosmsg.session.RegistrationSession) and writes the node's output
topics into a new bag, each output stamped with its source cloud's stamp (also
its log time), with a CSV row per pair and OUTPUT.params.yaml beside it, all
three under the output rule of clouds/outputs.py.  Clouds are fed in log-time
order and nothing is dropped for want of time.  A bad bag, or one where no pair
registered, raises ``BagError``; a bad cloud fails its pair and a corrupt
message is skipped and counted, as on the node.
"""

import contextlib
import csv
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from lie_registration.apps.tables import BAG_ROW_COLUMNS, csv_row
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.clouds.outputs import OutputError, Outputs
from lie_registration.rosmsg.bags import (AtomicBagWriter, bag_storage,
                                          bag_topics, BagError,
                                          is_bag_directory, iter_messages,
                                          open_reader, POINTCLOUD2,
                                          select_cloud_topics, STORAGES,
                                          typestore)

NODE_NAME = "/registration_node"


OUTPUT_TOPICS = {
    "transform": (NODE_NAME + "/transform",
                  "geometry_msgs/msg/TransformStamped"),
    "pose": (NODE_NAME + "/pose",
             "geometry_msgs/msg/PoseWithCovarianceStamped"),
    "scale": (NODE_NAME + "/scale", "geometry_msgs/msg/Vector3Stamped"),
    "aligned": (NODE_NAME + "/aligned", POINTCLOUD2),
    "odom": (NODE_NAME + "/odom", "nav_msgs/msg/Odometry"),
    "diagnostics": ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
    "tf_static": ("/tf_static", "tf2_msgs/msg/TFMessage"),
}


@dataclass
class BagSummary:
    """What ``process_bag`` did."""

    output: Path
    csv: Optional[Path]
    params: Path
    topics: Tuple[str, ...]
    clouds: int = 0
    pairs: int = 0
    ok: int = 0
    failed: int = 0
    bad_stamps: int = 0
    unpaired: int = 0
    out_of_order: int = 0              # sequential: older than the last
    corrupt: int = 0                   # messages that did not deserialize
    written: Dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def params_path(output) -> Path:
    """Return where process_bag writes the configuration: OUTPUT.params.yaml."""
    output = Path(output)
    return output.with_name(output.name + ".params.yaml")


def process_bag(input_bag, output_bag, *,
                config: Optional[NodeConfig] = None,
                csv_path=None, source_topic: Optional[str] = None,
                target_topic: Optional[str] = None,
                topic: Optional[str] = None, storage: Optional[str] = None,
                overwrite: bool = False, progress: Optional[bool] = None,
                inputs: Sequence = ()) -> BagSummary:
    """
    Register the clouds of ``input_bag`` as the node would; write the outputs.

    :param input_bag: rosbag2 directory, or a .db3 / .mcap file.
    :param output_bag: the bag to create (a directory); it must not exist
        unless ``overwrite`` (and then must be a bag: clouds/outputs.py).
    :param config: NodeConfig (``node.mode``, ``node.slop``,
        ``node.queue_size`` shape the pairing); None: the defaults.
    :param csv_path: write one row per pair here (``BAG_ROW_COLUMNS``).
    :param source_topic, target_topic, topic: override the topic rule.
    :param storage: ``sqlite3`` or ``mcap``; None: as the input.
    :param progress: show a progress bar (None: when stderr is a terminal).
    :param inputs: other files the run reads (a parameter file): never an
        output.
    :returns: BagSummary.
    :raises BagError: unreadable input, no usable topics, no pair formed
        or none registered, an output refused or not writable.  Nothing is
        left under the output names then.
    """
    t0 = time.perf_counter()
    cfg = config or NodeConfig()
    cfg.validate()
    input_bag, output_bag = Path(input_bag), Path(output_bag)
    if storage is not None and storage not in STORAGES:
        raise BagError(f"storage must be one of {', '.join(STORAGES)}, got "
                       f"{storage!r}")
    outputs = Outputs(inputs=[input_bag, *inputs], overwrite=overwrite)
    params = params_path(output_bag)
    try:
        outputs.claim(output_bag, "output bag", replaceable=is_bag_directory)
        if csv_path is not None:
            outputs.claim(csv_path, "CSV file")
        outputs.claim(params, "parameter file")
    except OutputError as err:
        raise BagError(str(err)) from None
    reader = open_reader(input_bag)
    try:
        selected = select_cloud_topics(
            bag_topics(reader), cfg.node.mode, source_topic=source_topic,
            target_topic=target_topic, topic=topic, bag=str(input_bag))
        summary = BagSummary(output_bag, None if csv_path is None
                             else Path(csv_path), params, selected)
        total = sum(c.msgcount for c in reader.connections
                    if c.topic in selected)
        with outputs, contextlib.ExitStack() as stack:
            bar = stack.enter_context(_progress_bar(total, progress))
            out = stack.enter_context(AtomicBagWriter(
                output_bag, storage or bag_storage(input_bag),
                store=typestore(), outputs=outputs))
            table = None
            if csv_path is not None:
                table = csv.DictWriter(stack.enter_context(open(
                    outputs.temporary(csv_path), "w", newline="")),
                    fieldnames=BAG_ROW_COLUMNS)
                table.writeheader()
            _register_all(reader, selected, cfg, input_bag, out, table,
                          summary, bar)
            summary.written = dict(out.counts)
            outputs.write_text(params, cfg.to_yaml())
    except OSError as err:
        raise BagError(f"{output_bag}: cannot write the outputs: "
                       f"{err.strerror}") from None
    finally:
        reader.close()
    summary.seconds = time.perf_counter() - t0
    return summary


def _register_all(reader, selected, cfg, input_bag, out, table, summary,
                  bar) -> None:
    """Pair and register every cloud; raise BagError if none registered."""
    from lie_registration.rosmsg import messages
    from lie_registration.rosmsg.session import (DIAGNOSTIC_NAME,
                                                 RegistrationSession)

    store = out.store
    session = RegistrationSession(cfg, messages.rosbags_types(store),
                                  NODE_NAME)
    out.set_custom_data("lie_registration.params",
                        cfg.to_yaml(comments=False))
    out.set_custom_data("lie_registration.input", str(input_bag.resolve()))
    out.set_custom_data("lie_registration.topics", " ".join(selected))
    index_of = {t: i for i, t in enumerate(selected)}
    failures: Counter = Counter()

    def error(log_ns: int, reason: str) -> None:
        diag = messages.diagnostic_array(
            session.types, log_ns, DIAGNOSTIC_NAME, messages.ERROR, reason,
            dict(session.counters(), error=reason), NODE_NAME)
        out.write(*OUTPUT_TOPICS["diagnostics"], log_ns, diag)

    corrupt: List[Tuple[str, int, str]] = []
    for name, log_ns, msg in iter_messages(reader, selected, store,
                                           corrupt=corrupt):
        while corrupt:                    # skipped before this message
            error(*corrupt.pop(0)[1:])
            summary.corrupt += 1
        summary.clouds += 1
        bar.update(1)
        try:
            pair = session.add(index_of[name], msg)
        except ValueError as err:
            summary.bad_stamps += 1
            error(log_ns, f"cloud without a usable stamp: {err}")
            continue
        outcome = None if pair is None else session.process(pair)
        if session.static_tf is not None:
            out.write(*OUTPUT_TOPICS["tf_static"], log_ns,
                      store.types[OUTPUT_TOPICS["tf_static"][1]](
                          transforms=[session.static_tf]))
            session.static_tf = None
        if outcome is None:       # unpaired yet, or the first of a chain
            continue
        _write_outcome(out, outcome, store)
        summary.pairs += 1
        if outcome.ok:
            summary.ok += 1
        else:
            summary.failed += 1
            failures[(outcome.reasons or (outcome.error,))[0]] += 1
        bar.set_postfix(ok=summary.ok, failed=summary.failed, refresh=False)
        if table is not None:
            table.writerow(csv_row(outcome))
    for _, log_ns, reason in corrupt:
        error(log_ns, reason)
        summary.corrupt += 1
    summary.unpaired = int(session.counters()["clouds_unpaired_dropped"])
    summary.out_of_order = session.out_of_order
    skipped = (f"; {summary.corrupt} corrupt message"
               f"{'s' if summary.corrupt != 1 else ''} skipped"
               if summary.corrupt else "")
    if summary.pairs == 0:
        raise BagError(
            f"{input_bag}: no pair formed from {summary.clouds} clouds on "
            f"{', '.join(selected)} (mode {cfg.node.mode}, slop "
            f"{cfg.node.slop} s{skipped}): nothing written")
    if summary.ok == 0:
        why = "; ".join(f"{n} x {reason}" for reason, n in
                        failures.most_common(2))
        raise BagError(
            f"{input_bag}: every pair failed ({summary.failed} of "
            f"{summary.pairs}{skipped}): {why}: nothing written")


def _write_outcome(out: AtomicBagWriter, outcome, store) -> None:
    stamp = outcome.stamp_ns
    for key in ("transform", "pose", "scale", "odom", "tf", "aligned",
                "diagnostics"):
        msg = outcome.messages.get(key)
        if msg is not None and key == "tf":
            msg = store.types[OUTPUT_TOPICS["tf"][1]](transforms=[msg])
        if msg is not None:
            out.write(*OUTPUT_TOPICS[key], stamp, msg)


class _NoBar:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n=1):
        pass

    def set_postfix(self, **kw):
        pass

    def close(self):
        pass


def _progress_bar(total: int, show: Optional[bool]):
    if show is False or (show is None and not sys.stderr.isatty()):
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, unit="cloud", desc="registering",
                file=sys.stderr, dynamic_ncols=True)


@dataclass
class BagOutput:
    """One pair's outputs read back from a bag (offline or recorded)."""

    stamp_ns: int
    estimate: Any                     # SimilarityEstimate (pose covariance)
    parent_frame: str
    child_frame: str
    diagnostics: Dict[str, str] = field(default_factory=dict)


def read_outputs(path, node_name: str = NODE_NAME) -> List[BagOutput]:
    """
    Return the transform/pose/scale outputs of a bag, sorted by stamp.

    Messages are matched by header stamp; the diagnostics are attached
    when their stamp is the pair's (as ``process_bag`` writes them).
    """
    from lie_registration.rosmsg import messages
    from lie_registration.rosmsg.sync import stamp_to_ns

    names = {node_name + "/transform": "transform",
             node_name + "/pose": "pose", node_name + "/scale": "scale",
             "/diagnostics": "diagnostics"}
    got: Dict[str, Dict[int, Any]] = {k: {} for k in names.values()}
    reader = open_reader(path)
    try:
        for topic, _, msg in iter_messages(reader, list(names)):
            got[names[topic]][stamp_to_ns(msg.header.stamp)] = msg
    finally:
        reader.close()
    out = []
    for stamp, tf in sorted(got["transform"].items()):
        est = messages.estimate_from_messages(
            tf, got["scale"].get(stamp), got["pose"].get(stamp))
        diag = got["diagnostics"].get(stamp)
        out.append(BagOutput(stamp, est, tf.header.frame_id,
                             tf.child_frame_id,
                             messages.status_values(diag) if diag else {}))
    return out
