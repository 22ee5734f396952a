"""Reading a user's files, atomic file writes and safe output paths.

`open_input` is the one way spn-viz opens a file a user hands it: a regular file once links
are resolved (never a FIFO, a device or a directory, so no open blocks and no read is
endless), at most a given size, read with that bound.

`atomic_path` writes to a temporary name beside the target, then renames it into place, so
an interrupted write never leaves a half file under the target name; temporary files that a
killed process left behind are swept on a later write to the same folder. `output_file`
builds a path inside an output folder from a name that may come from untrusted data.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from core.errors import SpnVizError

_UMASK = os.umask(0)
os.umask(_UMASK)

STALE_TMP_S = 3600.0
"""A temporary file of ours older than this (seconds) is a leftover of a killed write."""
TMP_MARK = "spn-viz-"
"""What names our temporary files: `.NAME.spn-viz-XXXXXXXX.tmp`."""
_TMP = re.compile(r"^\..+\.spn-viz-[A-Za-z0-9_]{8}\.tmp$")


class OutputError(SpnVizError):
    """An output path cannot be written (a directory, no permission, under a file, ...)."""


def _why(e: OSError) -> str:
    return e.strerror or type(e).__name__


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


@contextlib.contextmanager
def open_input(
    path: str | os.PathLike, max_bytes: int, what: str = "a file", error=SpnVizError
) -> Iterator[BinaryIO]:
    """Open a user's file for reading in binary: `error` (one line, naming the file) unless it
    is a regular file (links resolved) of at most `max_bytes`. The open never blocks: a FIFO
    is opened without waiting for a writer and refused."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not {what}") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({_why(e)})") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise error(f"{path}: is a directory, not {what}")
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: is {_kind(st.st_mode)}, not {what}")
        if st.st_size > max_bytes:
            raise error(
                f"{path}: {st.st_size} bytes, more than the limit of {max_bytes} for {what}"
            )
        os.set_blocking(fd, True)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with f:
        yield f


def read_input(
    path: str | os.PathLike, max_bytes: int, what: str = "a file", error=SpnVizError
) -> bytes:
    """The bytes of a user's file, opened by `open_input` and read with its bound (a file
    that grows past it while read is refused too)."""
    with open_input(path, max_bytes, what, error) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as e:
            raise error(f"{path}: cannot read ({_why(e)})") from None
    if len(data) > max_bytes:
        raise error(f"{path}: more than the limit of {max_bytes} bytes for {what}")
    return data


def read_input_json(
    path: str | os.PathLike, max_bytes: int, what: str = "a JSON file", error=SpnVizError
):
    """A user's JSON file, read by `read_input`: `error` (one line) for bytes that are not
    UTF-8 JSON, and for nesting too deep to parse."""
    data = read_input(path, max_bytes, what, error)
    return parse_json(data, f"{path}", what, error)


def parse_json(data: bytes | str, name: str, what: str = "JSON", error=SpnVizError):
    """JSON from bytes or text a user handed in: `error` naming `name` for what is not JSON,
    nesting too deep to parse included."""
    try:
        return json.loads(data)
    except RecursionError:
        raise error(f"{name}: {what} nested too deep to read") from None
    except (ValueError, TypeError) as e:
        raise error(f"{name}: not {what} ({' '.join(str(e).split())[:200]})") from None


def sweep_stale(folder: Path, older_than_s: float = STALE_TMP_S) -> list[Path]:
    """Remove the temporary files this program left in `folder` (named
    `.NAME.spn-viz-XXXXXXXX.tmp`, owned by this user, plain files, older than
    `older_than_s`); return them. Nothing else is touched, whatever its name."""
    gone = []
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return gone
    for e in entries:
        if not _TMP.match(e.name):
            continue
        try:
            st = e.stat(follow_symlinks=False)
            if (
                stat.S_ISREG(st.st_mode)
                and st.st_uid == os.getuid()
                and now - st.st_mtime > older_than_s
            ):
                os.unlink(e.path)
                gone.append(Path(e.path))
        except OSError:
            continue
    return gone


def _probe(folder: Path, path: Path) -> None:
    """Create and remove a temporary file in `folder`: the only sure test of writability
    (permissions, read-only mounts, pseudo file systems), leaving nothing behind."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".spn-viz-probe.", suffix=".tmp", dir=folder)
    except OSError as e:
        raise OutputError(f"{path}: cannot write in {folder} ({_why(e)})") from None
    os.close(fd)
    os.unlink(tmp)


def _existing_ancestor(path: Path) -> Path:
    for parent in path.parents:
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise OutputError(f"{path}: {parent} is a file, not a folder")
            return parent
    return Path(".")


def check_writable(path: str | os.PathLike, probe: bool = True) -> Path:
    """Raise `OutputError` (one line) if `path` cannot be written as a file; return it.
    With `probe`, a temporary file is made and removed in the nearest existing folder (the
    check before any work); nothing is left behind."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a directory; give a file name")
    try:
        st = os.stat(path)
    except OSError:
        st = None  # a new path (or a dangling link, replaced by the file)
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise OutputError(
            f"{path}: is {_kind(st.st_mode)}; spn-viz writes regular files or new paths only"
        )
    folder = _existing_ancestor(path)
    if probe:
        _probe(folder, path)
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{path}: cannot overwrite (permission denied)")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it replaces `path`.

    A path that cannot be written raises `OutputError` naming it before anything is
    written; an `OSError` while writing (disk full, ...) does too, and leaves the target as
    it was."""
    path = check_writable(path, probe=False)  # its own temporary file is the real test
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale(path.parent)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name}.{TMP_MARK}", suffix=".tmp", dir=path.parent
        )
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({_why(e)})") from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write ({_why(e)})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def output_dir(folder: str | os.PathLike) -> Path:
    """Create `folder` if needed; `OutputError` (one line) if it cannot be a writable folder."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: is a file, not a folder")
    if not folder.exists():
        _probe(_existing_ancestor(folder), folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{folder}: cannot create the folder ({_why(e)})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: cannot write in this folder (permission denied)")
    return folder


def output_file(folder: str | os.PathLike, stem: str, suffix: str) -> Path:
    """`folder`/`stem``suffix` with `stem` reduced to safe characters, guaranteed to lie in
    `folder` (names from scene files are untrusted: no `..`, no separators, no absolute)."""
    from core.scene import safe_name

    folder = Path(folder)
    name = safe_name(stem) + suffix
    out = folder / name
    if out.resolve().parent != folder.resolve():
        raise OutputError(f"{out}: would lie outside the output folder {folder}")
    return out
