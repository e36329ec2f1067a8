"""
Output files: one rule for what a command may write over, atomic writes.

The rule, for every command (align, reconstruct, bag, batch, demo):

* an output that is one of the run's inputs (the same file through any
  path or link, or a path inside an input directory) is refused, always;
* one path claimed twice by one run is refused (two outputs cannot share
  it);
* an output that exists is refused unless ``overwrite`` (the user's
  ``--overwrite``), and even then only a file, or a directory that holds
  nothing but what the command writes there (``replaceable``, e.g. a
  rosbag2 bag), is replaced: never a directory with other content, never
  a device, FIFO or socket (``/dev/full``, a named pipe);
* the output's directory must exist (checked before any work).

Writes are atomic: content goes to a hidden temporary beside the output,
``.<name>.lie-registration-part-<host>-<pid><suffix>`` (``temporary_name``;
the suffix kept so that writers which go by it still can), and is renamed
onto the output when complete; on any failure the temporary is removed.
``Outputs`` holds one run's outputs: claimed (checked) before the work,
renamed together at the end, none left when the run fails.  ``atomic``
does the same for one path written on its own.  ``is_temporary``
recognises the names, so that a batch can remove what a killed worker
left in its own directory and nothing else.
"""

import contextlib
import os
import shutil
import socket
import stat
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Tuple

from lie_registration.errors import LieRegistrationError

TOKEN = ".lie-registration-part-"


class OutputError(LieRegistrationError, ValueError):
    """An output path is refused; the one-line message names it and why."""


def temporary_name(path) -> Path:
    """Return the hidden temporary name of ``path`` (same folder, suffix)."""
    path = Path(path)
    return path.with_name(f".{path.name}{TOKEN}{socket.gethostname()}-"
                          f"{os.getpid()}{path.suffix}")


def is_temporary(name: str) -> bool:
    """Whether a file name is one of ``temporary_name``'s."""
    return name.startswith(".") and TOKEN in name


def _exists(path: Path) -> bool:
    return path.exists() or path.is_symlink()


def input_conflict(path, inputs: Iterable) -> str:
    """Return why ``path`` is, or lies in, an input ("" if it does not)."""
    path = Path(path)
    real = os.path.realpath(path)
    for given in inputs:
        if given is None or str(given) == "":
            continue
        other = os.path.realpath(given)
        if real == other or (_exists(path) and os.path.exists(other)
                             and os.path.samefile(path, other)):
            return f"is an input of this run ({given})"
        if os.path.isdir(other) and real.startswith(other.rstrip(os.sep)
                                                    + os.sep):
            return f"lies inside the input {given}"
    return ""


def check_output(path, *, overwrite: bool = False, inputs: Iterable = (),
                 what: str = "output",
                 replaceable: Optional[Callable[[Path], bool]] = None
                 ) -> Path:
    """
    Return ``path`` as a Path if the rule lets this run write it.

    :param inputs: paths the run reads (files or directories).
    :param replaceable: for a directory output: whether an existing path
        is such a directory, holding only what the command writes (only
        then may ``overwrite`` replace it).
    :raises OutputError: one line naming the path and what to do.
    """
    path = Path(path)
    why = input_conflict(path, inputs)
    if why:
        raise OutputError(f"{path}: the {what} {why}: refused (choose "
                          f"another name)")
    folder = path.parent
    if not folder.is_dir():
        raise OutputError(f"{path}: cannot write the {what}: directory "
                          f"{folder} does not exist")
    if not _exists(path):
        return path
    if replaceable is not None:             # a directory output
        if not replaceable(path):
            raise OutputError(f"{path}: the {what} exists and is not one "
                              f"this command writes: not replaced, even "
                              f"with --overwrite")
    elif path.is_dir() and not path.is_symlink():
        raise OutputError(f"{path}: the {what} is an existing directory: "
                          f"not replaced, even with --overwrite")
    elif not path.is_symlink() and not path.is_file():
        raise OutputError(f"{path}: the {what} is an existing "
                          f"{_special_kind(path)}, not a file: not replaced, "
                          f"even with --overwrite")
    if not overwrite:
        raise OutputError(f"{path}: the {what} exists already (use "
                          f"--overwrite to replace it)")
    return path


def _special_kind(path: Path) -> str:
    """Name what a path that is neither file nor directory is."""
    mode = path.lstat().st_mode
    for test, kind in ((stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"),
                       (stat.S_ISFIFO, "FIFO"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return kind
    return "special file"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def replace(tmp: Path, path: Path) -> None:
    """Move a complete temporary (file or directory) onto ``path``."""
    if tmp.is_dir() and path.is_dir() and not path.is_symlink():
        # os.replace cannot put a directory over a non-empty one: move the
        # old one aside first (checked replaceable by check_output).
        old = temporary_name(path.with_name(path.name + ".old"))
        os.rename(path, old)
        os.rename(tmp, path)
        _remove(old)
    else:
        os.replace(tmp, path)


@contextlib.contextmanager
def atomic(path) -> Iterator[Path]:
    """
    Yield a temporary for ``path``; on success move it onto ``path``.

    For a file the run owns already (a batch's in its own directory); an
    output of a single run is claimed through ``Outputs``.  On any
    exception the temporary is removed and the exception goes on.
    """
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` (usually a temporary); fsync it."""
    with open(path, "w", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


class Outputs:
    """
    The outputs of one run: checked before the work, renamed together.

    ``claim`` each output first (the rule above; a path claimed twice is
    refused); write each one into ``temporary(path)`` (or ``write_text``);
    leaving the ``with`` block renames every written temporary onto its
    output, in claim order, and an exception removes them all.
    """

    def __init__(self, inputs: Iterable = (), overwrite: bool = False):
        """Remember what the run reads and whether it may overwrite."""
        self.inputs: List = [p for p in inputs if p]
        self.overwrite = overwrite
        self._claimed: Dict[str, Path] = {}
        # claimed path -> (temporary, what to remove when done with it)
        self._written: Dict[str, Tuple[Path, Path]] = {}

    def claim(self, path, what: str = "output",
              replaceable: Optional[Callable[[Path], bool]] = None) -> Path:
        """Check ``path`` against the rule; return it as a Path."""
        key = os.path.realpath(path)
        if key in self._claimed:
            raise OutputError(f"{path}: given twice as an output of this "
                              f"run ({self._claimed[key]}): refused")
        out = check_output(path, overwrite=self.overwrite,
                           inputs=self.inputs, what=what,
                           replaceable=replaceable)
        self._claimed[key] = out
        return out

    def temporary(self, path, folder: bool = False) -> Path:
        """
        Return where to write a claimed output (hidden, beside it).

        With ``folder`` the temporary is ``<hidden directory>/<name>``:
        for writers that name their own files after the output's directory
        (a rosbag2 bag's storage file), so that the name is right when the
        output is moved into place.
        """
        key = os.path.realpath(path)
        if key not in self._claimed:
            raise OutputError(f"{path}: not claimed as an output")
        root = temporary_name(self._claimed[key])
        tmp = root
        if folder:
            root.mkdir()
            tmp = root / self._claimed[key].name
        self._written[key] = (tmp, root)
        return tmp

    def write_text(self, path, text: str) -> None:
        """Write a claimed text output (into its temporary)."""
        write_text(self.temporary(path), text)

    def discard(self) -> None:
        """Remove every temporary written so far."""
        for _, root in self._written.values():
            _remove(root)
        self._written.clear()

    def commit(self) -> List[Path]:
        """Move every written temporary onto its output; return them."""
        done = []
        try:
            for key, path in self._claimed.items():
                if key in self._written:
                    tmp, root = self._written[key]
                    replace(tmp, path)
                    _remove(root)
                    del self._written[key]
                    done.append(path)
        except BaseException:
            self.discard()
            raise
        return done

    def __enter__(self) -> "Outputs":
        """Start the run's writing."""
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        """Commit on success, discard on any exception."""
        if exc_type is None:
            self.committed = self.commit()
        else:
            self.discard()
        return False
