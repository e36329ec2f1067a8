"""
What a batch run works through: the manifest, read and checked before any work.

A manifest is a CSV of cloud pairs (columns ``source``, ``target``, optional
``initial``, ``model``, ``id``), a CSV with a ``bag`` column, or a directory of
rosbag2 bags (docs/cli.md).  Relative paths are relative to the manifest;
blank and ``#`` lines are skipped and line numbers are the file's.  Structure
errors (unreadable file, header, columns, field counts, ids) raise
``ManifestError`` naming file, line and field; what needs the clouds read is
the worker's to record.  A row that repeats an earlier one is kept as its
duplicate, not run twice.
"""

import hashlib
import os
import re
from dataclasses import dataclass, field
from typing import List, Optional

from lie_registration.apps.options import csv_rows
from lie_registration.errors import LieRegistrationError

PAIR_FIELDS = ("source", "target", "initial", "model", "id")
BAG_FIELDS = ("bag", "id")
BAG_SUFFIXES = (".mcap", ".db3")
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,119}")


class ManifestError(LieRegistrationError, ValueError):
    """The manifest cannot be used: nothing is run."""


@dataclass(frozen=True)
class Item:
    """One unit of work: a pair of cloud files or a bag."""

    kind: str                      # "pair" or "bag"
    row: int                       # line in the manifest (or rank in a scan)
    id: str                        # the result's file name (no extension)
    source: str = ""               # absolute paths ("" when the cell was)
    target: str = ""
    initial: str = ""              # as written; a file is made absolute
    model: str = ""
    bag: str = ""
    key: str = ""                  # inputs and settings (set by the driver)

    def identity(self) -> tuple:
        """Return what makes two rows the same work."""
        return (self.kind, self.source, self.target, self.initial,
                self.model, self.bag)


@dataclass
class Manifest:
    """The items of a manifest and the rows that repeat earlier ones."""

    path: str
    kind: str                      # "pair" or "bag"
    items: List[Item] = field(default_factory=list)
    # (repeated row, the earlier row it repeats)
    duplicates: List[tuple] = field(default_factory=list)


def read_manifest(path) -> Manifest:
    """Read and check a manifest (CSV file or directory of bags)."""
    path = os.path.abspath(os.path.expanduser(str(path)))
    if os.path.isdir(path):
        return _scan_bags(path)
    if not os.path.exists(path):
        raise ManifestError(f"{path}: no such manifest file or directory")
    lines = csv_rows(path, "a manifest is a CSV file or a directory of bags",
                     ManifestError, comments=True)
    if not lines:
        raise ManifestError(f"{path}: empty manifest (expected a header "
                            f"line such as 'source,target')")
    line, header = lines[0]
    header = [h.strip().lower() for h in header]
    kind = _check_header(path, line, header)
    base = os.path.dirname(path)
    items: List[Item] = []
    for line, cells in lines[1:]:
        if len(cells) != len(header):
            raise ManifestError(
                f"{path}, line {line}: {len(cells)} fields, the header has "
                f"{len(header)} ({','.join(header)})")
        values = dict(zip(header, (c.strip() for c in cells)))
        items.append(_item(kind, line, values, base))
    if not items:
        raise ManifestError(f"{path}: no rows below the header (line "
                            f"{line})")
    return _finish(path, kind, items)


def _check_header(path, line, header) -> str:
    where = f"{path}, line {line} (the header)"
    seen = set()
    for name in header:
        if not name:
            raise ManifestError(f"{where}: an empty column name")
        if name in seen:
            raise ManifestError(f"{where}: column {name!r} appears twice")
        seen.add(name)
    if "bag" in seen:
        kind, known = "bag", BAG_FIELDS
    elif "source" in seen or "target" in seen:
        kind, known = "pair", PAIR_FIELDS
    else:
        raise ManifestError(
            f"{where}: no 'source' and 'target' columns (cloud pairs) and "
            f"no 'bag' column (bags); got {','.join(header)}")
    unknown = [h for h in header if h not in known]
    if unknown:
        raise ManifestError(
            f"{where}: unknown column {unknown[0]!r} for a {kind} manifest "
            f"(known: {', '.join(known)})")
    if kind == "pair":
        for name in ("source", "target"):
            if name not in seen:
                raise ManifestError(f"{where}: no {name!r} column")
    return kind


def _absolute(value: str, base: str) -> str:
    if not value:
        return ""
    return os.path.normpath(os.path.join(base, os.path.expanduser(value)))


def _initial(value: str, base: str) -> str:
    """Keywords and numbers stay as written; anything else is a file."""
    if not value or value.isalpha() or _numbers(value) is not None:
        return value
    return _absolute(value, base)


def _numbers(value: str) -> Optional[List[float]]:
    """Return the numbers of a cell ("1 0 0 ..." or "1;0;0"), or None."""
    parts = value.replace(";", " ").split()
    try:
        return [float(p) for p in parts] if parts else None
    except ValueError:
        return None


def _item(kind: str, line: int, values: dict, base: str) -> Item:
    given = values.get("id", "")
    if kind == "bag":
        item = Item("bag", line, given, bag=_absolute(values["bag"], base))
    else:
        item = Item("pair", line, given,
                    source=_absolute(values["source"], base),
                    target=_absolute(values["target"], base),
                    initial=_initial(values.get("initial", ""), base),
                    model=values.get("model", "").lower())
    return item


def default_id(item: Item) -> str:
    """Return a readable, stable name: file stems and a hash of the row."""
    digest = hashlib.sha1(repr(item.identity()).encode()).hexdigest()[:8]
    if item.kind == "bag":
        stems = [_stem(item.bag)]
    else:
        stems = [_stem(item.source), _stem(item.target)]
    name = "__".join(s for s in stems if s) or item.kind
    return f"{name}-{digest}"


def _stem(path: str) -> str:
    name = os.path.basename(path.rstrip(os.sep))
    for suffix in (".ply", ".pcd", ".csv", ".npz") + BAG_SUFFIXES:
        if name.lower().endswith(suffix):
            name = name[:-len(suffix)]
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._-")[:40]


def _finish(path: str, kind: str, items: List[Item]) -> Manifest:
    """Name every item, refuse clashing ids, set duplicates apart."""
    manifest = Manifest(path, kind)
    first = {}
    by_id = {}
    for item in items:
        if item.id and not _ID.fullmatch(item.id):
            raise ManifestError(
                f"{path}, line {item.row}: id {item.id!r} is not a file name "
                f"(letters, digits, '.', '_', '-'; at most 120; not starting "
                f"with '.' or '-')")
        earlier = first.get(item.identity())
        if earlier is not None:
            manifest.duplicates.append((item, earlier))
            continue
        if not item.id:
            item = Item(**{**item.__dict__, "id": default_id(item)})
        clash = by_id.get(item.id)
        if clash is not None:
            raise ManifestError(
                f"{path}, line {item.row}: id {item.id!r} is already used "
                f"by line {clash.row}")
        first[item.identity()] = item
        by_id[item.id] = item
        manifest.items.append(item)
    return manifest


def _scan_bags(folder: str) -> Manifest:
    """Find every rosbag2 bag below ``folder`` (sorted by path)."""
    bags = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        if "metadata.yaml" in files:        # a bag (the folder itself too)
            bags.append(root)
            dirs[:] = []
            continue
        bags += [os.path.join(root, f) for f in sorted(files)
                 if f.lower().endswith(BAG_SUFFIXES)]
    if not bags:
        raise ManifestError(f"{folder}: no rosbag2 bags below it (a "
                            f"directory with metadata.yaml, or a .mcap / "
                            f".db3 file)")
    items = [Item("bag", rank, "", bag=bag)
             for rank, bag in enumerate(sorted(bags), start=1)]
    return _finish(folder, "bag", items)
