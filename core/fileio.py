"""Atomic file writes and safe output paths.

`atomic_path` writes to a temporary name beside the target, then renames it into place, so
an interrupted write never leaves a half file under the target name; temporary files that a
killed process left behind are swept on a later write to the same folder. `output_file`
builds a path inside an output folder from a name that may come from untrusted data.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from core.errors import SpnVizError

_UMASK = os.umask(0)
os.umask(_UMASK)

STALE_TMP_S = 3600.0
"""A temporary file of ours older than this (seconds) is a leftover of a killed write."""
_TMP = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")


class OutputError(SpnVizError):
    """An output path cannot be written (a directory, no permission, under a file, ...)."""


def _why(e: OSError) -> str:
    return e.strerror or type(e).__name__


def sweep_stale(folder: Path, older_than_s: float = STALE_TMP_S) -> list[Path]:
    """Remove `.NAME.XXXXXXXX.tmp` files in `folder` older than `older_than_s`; return them."""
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
            if e.is_file(follow_symlinks=False) and now - e.stat().st_mtime > older_than_s:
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
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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
