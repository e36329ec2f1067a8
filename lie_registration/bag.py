"""
rosbag2 bags through the registration, offline, without ROS or DDS.

``process_bag(INPUT, OUTPUT, ...)`` (the ``lie-registration bag``
command) reads the PointCloud2 topics of a rosbag2 bag (a directory with
metadata.yaml, or a single ``.db3`` / ``.mcap`` storage file), pairs the
clouds by exactly the node's rules and registers every pair with the
same core (lie_registration.session.RegistrationSession, which the node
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
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import (Any, Dict, Iterator, List, Mapping, Optional, Sequence,
                    Tuple)

import numpy as np

from lie_registration import so3
from lie_registration.config import RegistrationConfig

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
NODE_NAME = "/registration_node"
OUTPUT_TOPICS = {
    "transform": (NODE_NAME + "/transform",
                  "geometry_msgs/msg/TransformStamped"),
    "pose": (NODE_NAME + "/pose",
             "geometry_msgs/msg/PoseWithCovarianceStamped"),
    "scale": (NODE_NAME + "/scale", "geometry_msgs/msg/Vector3Stamped"),
    "aligned": (NODE_NAME + "/aligned", POINTCLOUD2),
    "diagnostics": ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
}
STORAGES = ("sqlite3", "mcap")
CSV_COLUMNS = (
    "stamp_ns", "parent_frame", "child_frame", "status",
    "rotation_qx", "rotation_qy", "rotation_qz", "rotation_qw",
    "rotation_angle_deg", "translation_x", "translation_y", "translation_z",
    "scale", "scale_sd", "rotation_sd_rad", "translation_sd_m",
    "noise_level", "cost", "num_inliers", "inlier_ratio", "iterations",
    "outer_iterations", "converged", "degenerate", "registration_ms",
    "error")
_SUFFIX_STORAGE = {".db3": "sqlite3", ".mcap": "mcap"}
_TYPESTORE = None


class BagError(ValueError):
    """A bag cannot be read or written; the one-line message says why."""


def _line(err: BaseException) -> str:
    """Return an exception's text on one line."""
    text = " ".join(str(err).split())
    return text or type(err).__name__


def typestore():
    """Return the rosbags typestore of ROS 2 Jazzy (built once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import get_typestore, Stores
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


# ---------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------

def bag_storage(path) -> str:
    """Return ``sqlite3`` or ``mcap``: the storage of a bag (dir or file)."""
    path = Path(path)
    if path.is_file():
        return _SUFFIX_STORAGE.get(path.suffix, "sqlite3")
    names = [p.suffix for p in path.iterdir()] if path.is_dir() else []
    return "mcap" if ".mcap" in names else "sqlite3"


def open_reader(path):
    """
    Open a rosbag2 bag for reading; return the opened rosbags Reader.

    ``path`` is a bag directory (with metadata.yaml) or one ``.db3`` or
    ``.mcap`` storage file.  Every failure is a BagError naming the bag:
    missing, not a bag, truncated or corrupt, not readable.
    """
    from rosbags.rosbag2 import Reader

    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag (expected a rosbag2 directory "
                       f"or a .db3 / .mcap file)")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        storage = sorted(p.name for p in path.iterdir()
                         if p.suffix in _SUFFIX_STORAGE)
        hint = (f"; an interrupted recording? its storage file "
                f"{path / storage[0]} can be read directly" if storage
                else "")
        raise BagError(f"{path}: not a rosbag2 bag (no metadata.yaml"
                       f"{hint})")
    if path.is_file() and path.suffix not in _SUFFIX_STORAGE:
        raise BagError(f"{path}: not a rosbag2 bag (expected a directory "
                       f"with metadata.yaml, or a .db3 or .mcap file)")
    try:
        reader = Reader(path)
        reader.open()
    except PermissionError as err:
        raise BagError(f"{path}: cannot read the bag: permission denied "
                       f"({err.filename})") from None
    except Exception as err:            # rosbags, sqlite, yaml, OS errors
        raise BagError(f"{path}: cannot read the bag (truncated or "
                       f"corrupt?): {_line(err)}") from None
    return reader


def bag_topics(reader) -> Dict[str, str]:
    """Return {topic: message type} of an opened reader."""
    return {c.topic: c.msgtype for c in reader.connections}


def _suffix_match(clouds: Sequence[str], suffix: str) -> List[str]:
    return [t for t in clouds
            if t.lstrip("/") == suffix or t.endswith("/" + suffix)]


def select_cloud_topics(topics: Mapping[str, str], mode: str, *,
                        source_topic: Optional[str] = None,
                        target_topic: Optional[str] = None,
                        topic: Optional[str] = None,
                        bag: str = "the bag") -> Tuple[str, ...]:
    """
    Return the cloud topics to register: (source, target) or (stream,).

    The rule (module docstring): pair mode takes the PointCloud2 topics
    ending in ``source/points`` and ``target/points`` unless named;
    sequential mode the only PointCloud2 topic, or the only one whose last
    component is ``points``, unless named.  Raises BagError naming the
    PointCloud2 topics the bag has when the rule finds none or several.
    """
    clouds = sorted(t for t, ty in topics.items() if ty == POINTCLOUD2)
    if not clouds:
        listed = ", ".join(f"{t} ({ty})" for t, ty in sorted(topics.items()))
        raise BagError(f"{bag}: no {POINTCLOUD2} topic (topics: "
                       f"{listed or 'none'})")
    have = ", ".join(clouds)

    def given(name, option):
        if name not in clouds:
            raise BagError(f"{bag}: {option} {name} is not a PointCloud2 "
                           f"topic of the bag (PointCloud2 topics: {have})")
        return name

    def pick(name, suffix, option):
        if name is not None:
            return given(name, option)
        found = _suffix_match(clouds, suffix)
        if len(found) != 1:
            what = "no" if not found else "more than one"
            raise BagError(f"{bag}: {what} PointCloud2 topic ends in "
                           f"{suffix} (PointCloud2 topics: {have}); name "
                           f"it with {option}")
        return found[0]

    if mode == "pair":
        source = pick(source_topic, "source/points", "--source-topic")
        target = pick(target_topic, "target/points", "--target-topic")
        if source == target:
            raise BagError(f"{bag}: source and target are the same topic "
                           f"{source}")
        return source, target
    if topic is not None:
        return (given(topic, "--topic"),)
    if len(clouds) == 1:
        return (clouds[0],)
    found = [t for t in clouds if t.rsplit("/", 1)[-1] == "points"]
    if len(found) == 1:
        return (found[0],)
    raise BagError(f"{bag}: sequential mode registers one cloud topic, and "
                   f"the bag has several (PointCloud2 topics: {have}); name "
                   f"it with --topic")


def iter_raw(reader, topics: Sequence[str]
             ) -> Iterator[Tuple[Any, int, bytes]]:
    """
    Yield (connection, log time ns, CDR bytes) of these topics in log order.

    A storage failure part-way (a truncated or corrupt bag) raises BagError
    naming where it happened, instead of the storage plugin's exception.
    """
    wanted = set(topics)
    conns = [c for c in reader.connections if c.topic in wanted]
    if not conns:
        return
    stream = reader.messages(connections=conns)
    last = "the first message"
    path = getattr(reader, "path", "the bag")
    while True:
        try:
            conn, stamp, raw = next(stream)
        except StopIteration:
            return
        except Exception as err:
            raise BagError(f"{path}: cannot read the bag after {last} "
                           f"(truncated or corrupt?): {_line(err)}") from None
        last = f"{conn.topic} at {stamp} ns"
        yield conn, stamp, raw


def iter_messages(reader, topics: Sequence[str], store=None
                  ) -> Iterator[Tuple[str, int, Any]]:
    """
    Yield (topic, log time ns, deserialized rosbags message) in log order.

    A storage or CDR failure part-way (a truncated or corrupt bag) raises
    BagError naming the topic and time where it happened.
    """
    store = store or typestore()
    path = getattr(reader, "path", "the bag")
    for conn, stamp, raw in iter_raw(reader, topics):
        try:
            msg = store.deserialize_cdr(raw, conn.msgtype)
        except Exception as err:
            raise BagError(f"{path}: message on {conn.topic} at {stamp} ns "
                           f"is not a valid {conn.msgtype} (truncated or "
                           f"corrupt?): {_line(err)}") from None
        yield conn.topic, stamp, msg


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------

def _check_output(path: Path, overwrite: bool, what: str = "output") -> None:
    parent = path.parent
    if not parent.is_dir():
        raise BagError(f"{path}: cannot write the {what}: directory {parent} "
                       f"does not exist")
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise BagError(f"{path}: the {what} exists already (use "
                       f"--overwrite to replace it)")


class AtomicBagWriter:
    """
    Write a rosbag2 bag that appears under its name only when complete.

    Use as a context manager: the bag is written into a hidden temporary
    directory beside ``path``; a clean exit closes it and renames it to
    ``path`` (replacing an existing one only with ``overwrite``), an
    exception removes it.  ``write(topic, msgtype, log_ns, msg)``
    serializes a rosbags message with the typestore.
    """

    def __init__(self, path, storage: str = "sqlite3", *,
                 overwrite: bool = False, store=None):
        """Prepare (nothing is created before ``__enter__``)."""
        if storage not in STORAGES:
            raise BagError(f"storage must be one of {', '.join(STORAGES)}, "
                           f"got {storage!r}")
        self.path = Path(path)
        self.storage = storage
        self.overwrite = overwrite
        self.store = store or typestore()
        self.counts: Dict[str, int] = {}
        self._conns: Dict[str, Any] = {}
        self._tmp: Optional[Path] = None
        self._writer = None

    def __enter__(self) -> "AtomicBagWriter":
        """Create the temporary bag."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        _check_output(self.path, self.overwrite, "output bag")
        try:
            self._tmp = Path(tempfile.mkdtemp(
                prefix=f".{self.path.name}.", suffix=".partial",
                dir=self.path.parent))
            plugin = (StoragePlugin.MCAP if self.storage == "mcap"
                      else StoragePlugin.SQLITE3)
            self._writer = Writer(self._tmp / self.path.name, version=9,
                                  storage_plugin=plugin)
            self._writer.open()
        except Exception as err:
            self._cleanup()
            raise BagError(f"{self.path}: cannot write the bag: "
                           f"{_line(err)}") from None
        return self

    def set_custom_data(self, key: str, value: str) -> None:
        """Store a string in the bag's metadata (custom_data)."""
        self._writer.set_custom_data(key, value)

    def write(self, topic: str, msgtype: str, log_ns: int, msg) -> None:
        """Serialize ``msg`` (a rosbags message) and write it."""
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype,
                                               typestore=self.store)
            self._conns[topic] = conn
            self.counts[topic] = 0
        data = self.store.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(log_ns), data)
        self.counts[topic] += 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        """Commit the bag on success, remove it on failure."""
        if exc_type is not None:
            try:
                self._writer.abort()
            finally:
                self._cleanup()
            return False
        try:
            self._writer.close()
            old = None
            if self.path.exists() or self.path.is_symlink():
                old = self._tmp / ".replaced"
                os.rename(self.path, old)
            os.rename(self._tmp / self.path.name, self.path)
        except Exception as err:
            self._cleanup()
            raise BagError(f"{self.path}: cannot write the bag: "
                           f"{_line(err)}") from None
        self._cleanup()
        return False

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


class _AtomicText:
    """A text file written as ``path.part`` and renamed when complete."""

    def __init__(self, path, overwrite: bool):
        self.path = None if path is None else Path(path)
        self.overwrite = overwrite
        self.file = None

    def __enter__(self):
        if self.path is None:
            return None
        _check_output(self.path, self.overwrite, "file")
        self._part = self.path.with_name(self.path.name + ".part")
        try:
            self.file = open(self._part, "w", newline="")
        except OSError as err:
            raise BagError(f"{self.path}: cannot write: {err.strerror}"
                           ) from None
        return self.file

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self.file is None:
            return False
        self.file.close()
        if exc_type is not None:
            self._part.unlink(missing_ok=True)
            return False
        os.replace(self._part, self.path)
        return False


# ---------------------------------------------------------------------------
# Offline processing
# ---------------------------------------------------------------------------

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
    accumulated pose); the statistics are the pair's.
    """
    row = dict.fromkeys(CSV_COLUMNS, "")
    row["stamp_ns"] = outcome.stamp_ns
    if not outcome.ok:
        row.update(status="error", error=outcome.error)
        return row
    result = outcome.result
    tf = outcome.messages["transform"]
    est = result.estimate
    published = outcome.published
    sd = published.standard_deviations
    qx, qy, qz, qw = so3.to_quaternion(published.rotation)
    angle = so3.axis_angle(published.rotation)[1]
    good = result.converged and not est.degenerate
    row.update(
        parent_frame=tf.header.frame_id, child_frame=tf.child_frame_id,
        status="ok" if good else "warn",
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
    return row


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
    from lie_registration.ros import messages
    from lie_registration.session import DIAGNOSTIC_NAME, RegistrationSession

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
    _check_output(output_bag, overwrite, "output bag")
    if csv_path is not None:
        _check_output(Path(csv_path), overwrite, "CSV file")
    params = params_path(output_bag)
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
                    _AtomicText(csv_path, overwrite) as table:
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
    for key in ("transform", "pose", "scale", "aligned", "diagnostics"):
        msg = outcome.messages.get(key)
        if msg is not None:
            out.write(*OUTPUT_TOPICS[key], stamp, msg)
        if key == "transform" and msg is not None and cfg.node.publish_tf:
            tf = store.types[OUTPUT_TOPICS["tf"][1]](transforms=[msg])
            out.write(*OUTPUT_TOPICS["tf"], stamp, tf)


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


# ---------------------------------------------------------------------------
# Reading results back
# ---------------------------------------------------------------------------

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
    from lie_registration.ros import messages
    from lie_registration.ros.sync import stamp_to_ns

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
