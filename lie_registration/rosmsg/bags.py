"""
rosbag2 bags through rosbags: reading, choosing topics, writing atomically.

``open_reader`` opens a bag directory (metadata.yaml) or a single ``.db3``
/ ``.mcap`` storage file; ``select_cloud_topics`` picks the PointCloud2
topics by the node's naming rules; ``iter_raw`` / ``iter_messages`` yield
its messages in log-time order (CDR bytes, or deserialized with the ROS 2
Jazzy typestore).  ``AtomicBagWriter`` writes a new bag under a hidden
name beside the output and renames it only when complete
(clouds/outputs.py), so a half-written bag never carries the final name.
Every failure is a ``BagError`` with a one-line message naming the bag and
the problem.
Used by the bag tools (apps/bag.py), the demo and the replayer (ros/).
"""

from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

from lie_registration.errors import LieRegistrationError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


STORAGES = ("sqlite3", "mcap")


_SUFFIX_STORAGE = {".db3": "sqlite3", ".mcap": "mcap"}


_TYPESTORE = None


class BagError(LieRegistrationError, ValueError):
    """A bag cannot be read or written; the one-line message says why."""


def one_line(err: BaseException) -> str:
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
                       f"corrupt?): {one_line(err)}") from None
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


def cloud_stream(path, topic: Optional[str] = None) -> Tuple[str, int]:
    """Return the bag's sequential-mode cloud topic and its message count."""
    reader = open_reader(path)
    try:
        (name,) = select_cloud_topics(bag_topics(reader), "sequential",
                                      topic=topic, bag=str(path))
        return name, sum(c.msgcount for c in reader.connections
                         if c.topic == name)
    finally:
        reader.close()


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
                           f"(truncated or corrupt?): {one_line(err)}") from None
        last = f"{conn.topic} at {stamp} ns"
        yield conn, stamp, raw


def iter_messages(reader, topics: Sequence[str], store=None,
                  corrupt: Optional[List[Tuple[str, int, str]]] = None
                  ) -> Iterator[Tuple[str, int, Any]]:
    """
    Yield (topic, log time ns, deserialized rosbags message) in log order.

    A message that is not a valid instance of its type (a corrupt CDR
    payload) raises BagError naming the topic and time, or, given a list
    ``corrupt``, is skipped and described there (as the node skips a bad
    message) and recorded there as (topic, log time ns, reason); a storage
    failure part-way (a truncated bag) always raises.
    """
    store = store or typestore()
    path = getattr(reader, "path", "the bag")
    for conn, stamp, raw in iter_raw(reader, topics):
        try:
            msg = store.deserialize_cdr(raw, conn.msgtype)
        except Exception as err:
            text = (f"message on {conn.topic} at {stamp} ns is not a valid "
                    f"{conn.msgtype} (truncated or corrupt?): "
                    f"{one_line(err)}")
            if corrupt is None:
                raise BagError(f"{path}: {text}") from None
            corrupt.append((conn.topic, stamp, text))
            continue
        yield conn.topic, stamp, msg


def is_bag_directory(path) -> bool:
    """
    Whether ``path`` is a rosbag2 directory and holds nothing else.

    metadata.yaml and storage files (.db3 with its -shm / -wal, .mcap)
    only: what a bag writer makes, and so what ``--overwrite`` may replace.
    """
    path = Path(path)
    if not (path / "metadata.yaml").is_file():
        return False
    return all(p.is_file() and (p.name == "metadata.yaml" or p.suffix in (
        ".db3", ".mcap", ".db3-shm", ".db3-wal")) for p in path.iterdir())


class AtomicBagWriter:
    """
    Write a rosbag2 bag that appears under its name only when complete.

    Use as a context manager: the bag is written under a hidden temporary
    name beside ``path`` (clouds/outputs.py) and moved onto ``path`` when
    the block ends cleanly; an exception removes it.  ``path`` follows the
    output rule: an existing one only with ``overwrite``, and only if it
    is a bag (``is_bag_directory``).  Given ``outputs`` (an Outputs that
    has claimed ``path``), the bag is committed with that run's other
    outputs instead.  ``write(topic, msgtype, log_ns, msg)`` serializes a
    rosbags message with the typestore.
    """

    def __init__(self, path, storage: str = "sqlite3", *,
                 overwrite: bool = False, store=None, outputs=None):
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
        self._outputs = outputs
        self._own = None
        self._writer = None

    def __enter__(self) -> "AtomicBagWriter":
        """Check the output and create the temporary bag."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        from lie_registration.clouds.outputs import Outputs

        if self._outputs is None:
            self._own = Outputs(overwrite=self.overwrite)
            self._own.claim(self.path, "output bag",
                            replaceable=is_bag_directory)
        outputs = self._outputs or self._own
        try:
            plugin = (StoragePlugin.MCAP if self.storage == "mcap"
                      else StoragePlugin.SQLITE3)
            self._writer = Writer(outputs.temporary(self.path, folder=True),
                                  version=9, storage_plugin=plugin)
            self._writer.open()
        except Exception as err:
            outputs.discard()
            raise BagError(f"{self.path}: cannot write the bag: "
                           f"{one_line(err)}") from None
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
        """Close and commit the bag on success, remove it on failure."""
        outputs = self._outputs or self._own
        if exc_type is not None:
            # The bag is discarded: a failing abort (a signal can land in
            # the middle of a write) must not replace the exception in hand.
            try:
                self._writer.abort()
            except Exception:
                pass
            finally:
                outputs.discard()
            return False
        try:
            self._writer.close()
            if self._own is not None:
                self._own.commit()
        except Exception as err:
            outputs.discard()
            raise BagError(f"{self.path}: cannot write the bag: "
                           f"{one_line(err)}") from None
        return False
