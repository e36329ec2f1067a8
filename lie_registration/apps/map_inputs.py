"""
What ``lie-registration map`` reads: drives, loose scans and given pairs.

INPUT is one of

* a rosbag2 bag (a directory with metadata.yaml, or a .db3 / .mcap file):
  one drive, the PointCloud2 topic chosen by ``lie-registration bag``'s
  sequential rule (``--topic``, else the only one, else the one named
  ``points``); a message that is not a usable cloud is skipped and
  counted;
* a directory of cloud files (PLY, PCD, CSV, NPZ; clouds/files.py) in name
  order: one drive, or loose scans of one site with ``--unordered``; a
  ``times.txt`` beside them (stamps in ns, one a line, as clouds/
  drive_files.py writes) gives their stamps;
* a batch manifest (apps/manifest.py): a CSV with a ``bag`` column or a
  directory of bags (each bag a drive of the same streets, recorded
  apart), or a CSV of cloud pairs (every file a loose scan; the rows are
  the pairs to register, from the row's ``initial`` or the
  configuration's ``outer.initial``).

``read_input`` returns an ``Input``: drives (each a lazy iterable of
clouds, read once, in order), scans, pairs, and the count of skipped
messages or files.
"""

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, List, Optional, Tuple

import numpy as np

from lie_registration.clouds.cloud import Cloud, CloudError
from lie_registration.errors import LieRegistrationError

CLOUD_SUFFIXES = (".ply", ".pcd", ".csv", ".npz")
BAG_SUFFIXES = (".db3", ".mcap")
TIMES = "times.txt"


class MapInputError(LieRegistrationError, ValueError):
    """INPUT is not a bag, a directory of clouds or a manifest."""


@dataclass
class Drive:
    """A sequence of clouds read lazily (``clouds()``), with its name."""

    name: str
    clouds: Callable[[], Iterable[Cloud]]
    count: Optional[int] = None            # clouds, when known up front


@dataclass
class Input:
    """Everything INPUT holds (module docstring)."""

    kind: str                              # bag | directory | manifest
    drives: List[Drive] = field(default_factory=list)
    scans: List[Tuple[str, Cloud]] = field(default_factory=list)
    # (target scan, source scan, initial spec) for pair manifests.
    pairs: List[Tuple[int, int, object]] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)


def is_bag(path: Path) -> bool:
    """Return whether ``path`` looks like one rosbag2 bag."""
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or \
        (path.is_file() and path.suffix in BAG_SUFFIXES)


def cloud_files(folder: Path) -> List[Path]:
    """Return the cloud files of a directory in name order."""
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in CLOUD_SUFFIXES)


def read_input(path, *, unordered: bool = False,
               topic: Optional[str] = None,
               covariance_kind: str = "absolute") -> Input:
    """Return what INPUT holds (module docstring); MapInputError if none."""
    p = Path(path)
    if not p.exists():
        raise MapInputError(f"{p}: no such bag, directory or manifest")
    if is_bag(p):
        out = Input("bag")
        out.drives.append(_bag_drive(p, topic, covariance_kind, out))
        return out
    if p.is_dir() and cloud_files(p):
        return _directory(p, unordered, covariance_kind)
    if p.is_dir() or p.suffix.lower() == ".csv":
        return _manifest(p, topic, covariance_kind)
    raise MapInputError(f"{p}: not a bag, a directory of cloud files "
                        f"({', '.join(CLOUD_SUFFIXES)}) or a manifest (.csv)")


def _directory(folder: Path, unordered: bool, kind: str) -> Input:
    from lie_registration.clouds.files import CloudFileError, read_cloud
    files = cloud_files(folder)
    stamps = _stamps(folder, len(files))
    out = Input("directory")

    def clouds():
        for f, stamp in zip(files, stamps):
            try:
                cloud = read_cloud(f, covariance_kind=kind)
            except CloudFileError as err:
                out.skipped.append(str(err))
                continue
            cloud.stamp = stamp
            yield f.name, cloud
    if unordered:
        out.scans.extend(clouds())
    else:
        out.drives.append(Drive(folder.name, lambda: (c for _, c in clouds()),
                                len(files)))
    return out


def _stamps(folder: Path, n: int) -> List[Optional[int]]:
    path = folder / TIMES
    if not path.is_file():
        return [None] * n
    try:
        values = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as err:
        raise MapInputError(f"{path}: not one stamp (ns) a line: {err}") \
            from None
    if len(values) != n:
        raise MapInputError(f"{path}: {len(values)} stamps for {n} clouds")
    return [int(v) for v in values]


def _bag_drive(path: Path, topic: Optional[str], kind: str,
               out: Input) -> Drive:
    from lie_registration.rosmsg.bags import cloud_stream, open_reader
    name, count = cloud_stream(path, topic)

    def clouds():
        from lie_registration.rosmsg.bags import iter_messages
        from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
        bag = open_reader(path)
        try:
            for _, stamp, msg in iter_messages(bag, [name]):
                try:
                    yield from_pointcloud2(msg, covariance_kind=kind)
                except (CloudError, ValueError) as err:
                    out.skipped.append(f"{path} {name} at {stamp} ns: "
                                       f"{err}")
        finally:
            bag.close()
    return Drive(f"{path.name}{name}", clouds, count)


def _manifest(path: Path, topic: Optional[str], kind: str) -> Input:
    from lie_registration.registration.errors import RegistrationInputError
    from lie_registration.registration.initial import parse_initial
    from lie_registration.apps.manifest import ManifestError, read_manifest
    from lie_registration.clouds.files import CloudFileError, read_cloud
    try:
        man = read_manifest(str(path))
    except ManifestError as err:
        raise MapInputError(str(err)) from None
    out = Input("manifest")
    if man.kind == "bag":
        for item in man.items:
            out.drives.append(_bag_drive(Path(item.bag), topic, kind, out))
        return out
    index = {}
    for item in man.items:
        ends = []
        for f in (item.target, item.source):
            if f not in index:
                try:
                    cloud = read_cloud(f, covariance_kind=kind)
                except CloudFileError as err:
                    out.skipped.append(f"row {item.row}: {err}")
                    break
                index[f] = len(out.scans)
                out.scans.append((os.path.basename(f), cloud))
            ends.append(index[f])
        if len(ends) < 2:
            continue
        try:
            initial = parse_initial(item.initial)
        except RegistrationInputError as err:
            out.skipped.append(f"row {item.row}: {err}")
            continue
        out.pairs.append((ends[0], ends[1], initial))
    return out
