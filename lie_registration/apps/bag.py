"""
rosbag2 bags through the registration, offline, without ROS or DDS.

``process_bag(INPUT, OUTPUT, ...)`` (the ``lie-registration bag``
command) reads the PointCloud2 topics of a rosbag2 bag (a directory with
metadata.yaml, or a single ``.db3`` / ``.mcap`` storage file), pairs the
clouds by exactly the node's rules and registers every pair with the
same core (lie_registration.rosmsg.session.RegistrationSession, which the node
runs too), and writes the node's output topics into a new bag:

* ``/registration_node/transform`` (geometry_msgs/msg/TransformStamped),
  ``/registration_node/pose`` (PoseWithCovarianceStamped),
  ``/registration_node/scale`` (Vector3Stamped), ``/diagnostics``
  (DiagnosticArray), ``/registration_node/aligned`` (PointCloud2, when
  ``node.publish_aligned``) and ``/tf`` (tf2_msgs/msg/TFMessage, when
  ``node.publish_tf``, as the node does where tf2_ros is importable);
* every output of a pair has the source cloud's header stamp, and that
  stamp is also its log (receive) time, so outputs are ordered by data
  time.  The diagnostics carry that stamp too (the node stamps them with
  its clock instead).

Which topics: in pair mode (``node.mode``) the source topic is the
PointCloud2 topic named ``source/points`` or ending in ``/source/points``,
the target likewise ``target/points``; ``source_topic`` / ``target_topic``
name them explicitly.  In sequential mode ``topic`` names the stream, by
default the only PointCloud2 topic, or else the only one whose last name
component is ``points``.  Clouds go into the pairing in the bag's log-time
order, which is the order a replay delivers them.  Unlike a node that
falls behind, nothing is dropped for want of time (the node's
``worker_queue`` does not apply).

Beside the bag: one CSV row per pair (``CSV_COLUMNS``, the published
estimate: in sequential mode the accumulated pose with the pair's
statistics) and ``OUTPUT.params.yaml``, the configuration used (also in
the bag's metadata custom_data).  The bag is written into a hidden
temporary directory beside OUTPUT and renamed to OUTPUT only when it is
complete; on any failure it is removed, so a half-written bag never
carries the final name.  The CSV is written the same way.

Bad bags (missing, truncated, unreadable, without PointCloud2 topics)
raise ``BagError`` with a one-line message that names the bag and the
problem.  A bad cloud inside a good bag does not: like the node, the pair
fails (diagnostics ERROR, CSV status ``error``) and processing goes on.
"""

import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from lie_registration.estimation import so3
from lie_registration.registration.config import RegistrationConfig
from lie_registration.rosmsg.bags import (AtomicBagWriter, AtomicText,
                                          bag_storage, bag_topics, BagError,
                                          check_output, iter_messages,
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


# What a table row says about an estimate (also apps/batch.py's columns).
ESTIMATE_COLUMNS = (
    "rotation_qx", "rotation_qy", "rotation_qz", "rotation_qw",
    "rotation_angle_deg", "translation_x", "translation_y", "translation_z",
    "scale", "scale_sd", "rotation_sd_rad", "translation_sd_m",
    "noise_level", "cost", "num_inliers", "inlier_ratio", "iterations",
    "outer_iterations", "converged", "degenerate", "registration_ms")
CSV_COLUMNS = (("stamp_ns", "parent_frame", "child_frame", "status")
               + ESTIMATE_COLUMNS + ("reasons", "error"))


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
    written: Dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def csv_row(outcome) -> Dict[str, Any]:
    """
    Return the CSV row of one Outcome of RegistrationSession.process.

    The pose columns are the estimate the output topics carry
    (``outcome.published``: the pair's estimate, or in sequential mode the
    accumulated pose); the statistics are the pair's.  ``status`` is the
    verdict ("ok", "suspect", "failed"; a "failed" pair publishes nothing
    but its row keeps the estimate) or "error" (no estimate at all);
    ``reasons`` says why a pair is not "ok".
    """
    row = dict.fromkeys(CSV_COLUMNS, "")
    row["stamp_ns"] = outcome.stamp_ns
    result = outcome.result
    if result is None:
        row.update(status="error", error=outcome.error)
        return row
    tf = outcome.messages.get("transform")
    row.update(
        parent_frame=tf.header.frame_id if tf is not None else "",
        child_frame=tf.child_frame_id if tf is not None else "",
        status=result.status, reasons="; ".join(result.reasons),
        error=outcome.error or "")
    row.update(estimate_columns(result, outcome.published))
    return row


def estimate_columns(result, published=None) -> Dict[str, Any]:
    """
    Return the ``ESTIMATE_COLUMNS`` of a RegistrationResult.

    The pose columns are ``published`` (None: the result's estimate), the
    statistics the result's; floats as their shortest exact text.
    """
    est = result.estimate
    published = published or est
    sd = published.standard_deviations
    qx, qy, qz, qw = so3.to_quaternion(published.rotation)
    angle = so3.axis_angle(published.rotation)[1]
    return dict(
        rotation_qx=repr(float(qx)), rotation_qy=repr(float(qy)),
        rotation_qz=repr(float(qz)), rotation_qw=repr(float(qw)),
        rotation_angle_deg=repr(math.degrees(angle)),
        translation_x=repr(float(published.translation[0])),
        translation_y=repr(float(published.translation[1])),
        translation_z=repr(float(published.translation[2])),
        scale=repr(float(published.scale)), scale_sd=repr(float(sd[6])),
        rotation_sd_rad=repr(float(np.linalg.norm(sd[:3]))),
        translation_sd_m=repr(float(np.linalg.norm(sd[3:6]))),
        noise_level=repr(float(est.noise_level)),
        cost=repr(float(est.cost)), num_inliers=int(result.num_inliers),
        inlier_ratio=repr(float(result.inlier_ratio)),
        iterations=int(est.iterations),
        outer_iterations=int(result.outer_iterations),
        converged=bool(result.converged),
        degenerate=est.degeneracy or "no",
        registration_ms=f"{1e3 * result.timing['total']:.3f}")


def params_path(output) -> Path:
    """Return where process_bag writes the configuration: OUTPUT.params.yaml."""
    output = Path(output)
    return output.with_name(output.name + ".params.yaml")


def process_bag(input_bag, output_bag, *,
                config: Optional[RegistrationConfig] = None,
                csv_path=None, source_topic: Optional[str] = None,
                target_topic: Optional[str] = None,
                topic: Optional[str] = None, storage: Optional[str] = None,
                overwrite: bool = False,
                progress: Optional[bool] = None) -> BagSummary:
    """
    Register the clouds of ``input_bag`` as the node would; write the outputs.

    :param input_bag: rosbag2 directory, or a .db3 / .mcap file.
    :param output_bag: the bag to create (a directory); it must not exist
        unless ``overwrite``.
    :param config: RegistrationConfig (``node.mode``, ``node.slop``,
        ``node.queue_size`` shape the pairing); None: the defaults.
    :param csv_path: write one row per pair here (``CSV_COLUMNS``).
    :param source_topic, target_topic, topic: override the topic rule.
    :param storage: ``sqlite3`` or ``mcap``; None: as the input.
    :param progress: show a progress bar (None: when stderr is a terminal).
    :returns: BagSummary.
    :raises BagError: unreadable input, no usable topics, no pair formed,
        the output cannot be written.  Nothing is left under the output
        names then.
    """
    from lie_registration.rosmsg import messages
    from lie_registration.rosmsg.session import (DIAGNOSTIC_NAME,
                                                 RegistrationSession)

    t0 = time.perf_counter()
    cfg = config or RegistrationConfig()
    cfg.validate()
    input_bag, output_bag = Path(input_bag), Path(output_bag)
    if output_bag.resolve() == input_bag.resolve() or (
            input_bag.resolve() in output_bag.resolve().parents):
        raise BagError(f"{output_bag}: the output must not be the input bag "
                       f"or lie inside it")
    if storage is not None and storage not in STORAGES:
        raise BagError(f"storage must be one of {', '.join(STORAGES)}, got "
                       f"{storage!r}")
    check_output(output_bag, overwrite, "output bag")
    if csv_path is not None:
        check_output(Path(csv_path), overwrite, "CSV file")
    params = params_path(output_bag)
    check_output(params, overwrite, "parameter file")
    reader = open_reader(input_bag)
    try:
        selected = select_cloud_topics(
            bag_topics(reader), cfg.node.mode, source_topic=source_topic,
            target_topic=target_topic, topic=topic, bag=str(input_bag))
        store = typestore()
        session = RegistrationSession(cfg, messages.rosbags_types(store),
                                      NODE_NAME)
        summary = BagSummary(output_bag, None if csv_path is None
                             else Path(csv_path), params, selected)
        index_of = {t: i for i, t in enumerate(selected)}
        total = sum(c.msgcount for c in reader.connections
                    if c.topic in index_of)
        bar = _progress_bar(total, progress)
        try:
            with AtomicBagWriter(output_bag, storage or bag_storage(input_bag),
                                 overwrite=overwrite, store=store) as out, \
                    AtomicText(csv_path, overwrite) as table:
                writer = None
                if table is not None:
                    writer = csv.DictWriter(table, fieldnames=CSV_COLUMNS)
                    writer.writeheader()
                out.set_custom_data("lie_registration.params",
                                    cfg.to_yaml(comments=False))
                out.set_custom_data("lie_registration.input",
                                    str(input_bag.resolve()))
                out.set_custom_data("lie_registration.topics",
                                    " ".join(selected))
                for name, log_ns, msg in iter_messages(reader, selected,
                                                       store):
                    summary.clouds += 1
                    bar.update(1)
                    try:
                        pair = session.add(index_of[name], msg)
                    except ValueError as err:
                        summary.bad_stamps += 1
                        reason = f"cloud without a usable stamp: {err}"
                        diag = messages.diagnostic_array(
                            session.types, log_ns, DIAGNOSTIC_NAME,
                            messages.ERROR, reason,
                            dict(session.counters(), error=reason),
                            NODE_NAME)
                        out.write(*OUTPUT_TOPICS["diagnostics"], log_ns, diag)
                        continue
                    if pair is None:
                        continue
                    outcome = session.process(pair)
                    if session.static_tf is not None:
                        out.write(*OUTPUT_TOPICS["tf_static"], log_ns,
                                  store.types[OUTPUT_TOPICS["tf_static"][1]](
                                      transforms=[session.static_tf]))
                        session.static_tf = None
                    if outcome is None:         # the first cloud of a chain
                        continue
                    _write_outcome(out, outcome, cfg, store)
                    summary.pairs += 1
                    if outcome.ok:
                        summary.ok += 1
                    else:
                        summary.failed += 1
                    bar.set_postfix(ok=summary.ok, failed=summary.failed,
                                    refresh=False)
                    if writer is not None:
                        writer.writerow(csv_row(outcome))
                if summary.pairs == 0:
                    raise BagError(
                        f"{input_bag}: no pair formed from {summary.clouds} "
                        f"clouds on {', '.join(selected)} (mode "
                        f"{cfg.node.mode}, slop {cfg.node.slop} s): nothing "
                        f"written")
                summary.written = dict(out.counts)
        finally:
            bar.close()
    finally:
        reader.close()
    dropped = session.counters()["clouds_unpaired_dropped"]
    summary.unpaired = int(dropped)
    try:
        cfg.to_yaml(str(params) + ".part")
        os.replace(str(params) + ".part", params)
    except OSError as err:
        raise BagError(f"{params}: cannot write: {err.strerror}") from None
    summary.seconds = time.perf_counter() - t0
    return summary


def _write_outcome(out: AtomicBagWriter, outcome, cfg, store) -> None:
    stamp = outcome.stamp_ns
    for key in ("transform", "pose", "scale", "odom", "tf", "aligned",
                "diagnostics"):
        msg = outcome.messages.get(key)
        if msg is not None and key == "tf":
            msg = store.types[OUTPUT_TOPICS["tf"][1]](transforms=[msg])
        if msg is not None:
            out.write(*OUTPUT_TOPICS[key], stamp, msg)


class _NoBar:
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
