"""Writing files so that a crash never leaves a half-written one behind."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from .errors import OmslamError


class _Yaml12Floats(yaml.SafeLoader):
    """PyYAML's safe loader, except that a number in exponent form without a point or without the
    exponent's sign (1e-4, 2.5e3) is a number, as YAML 1.2 reads it; YAML 1.1 made it text, and a
    config's 1e-4 was refused as "expected a number"."""


_Yaml12Floats.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def read_yaml(text: str) -> Any:
    """The YAML document ``text`` (safe: plain data only), its numbers read as YAML 1.2 reads them."""
    return yaml.load(text, Loader=_Yaml12Floats)  # noqa: S506 (a SafeLoader)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_file_target(path: str | Path) -> Path:
    """``path`` as a Path, or an error if it is a folder (checked before work whose result it is to hold)."""
    path = Path(path)
    if path.is_dir():
        raise OmslamError(path, "is a folder: give the path of a file to write")
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only on success.

    The file gets the mode a plain ``open()`` would give it (0666 less the umask: mkstemp's 0600
    would hide results from the other users of a shared machine), is flushed to disk before the
    rename, and the folder after it, so a crash leaves the old file or the new one, never a part.
    ``durable`` False skips the two flushes, for a cache entry: its reader checks what it reads and
    computes it again, and a crash of the machine (not of the process) may leave such a file empty.
    The flushes are half of a small file's write on the development machine (0.8-0.9 ms against
    0.4 ms), more on a network file system, and a run writes a cache entry for every keyframe and
    every pair it registers."""
    path = check_file_target(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    except OSError as exc:
        raise OmslamError(path, f"cannot write here ({exc.strerror or exc})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())
        if durable:
            _fsync(tmp_path)
        os.replace(tmp_path, path)
        if durable:
            _fsync(path.parent, directory=True)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def contents_replaced(folder: str | Path, marker: str) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``folder`` to fill; on success what it holds
    replaces what ``folder`` holds, on failure (or a kill while filling) ``folder`` is left as it
    was. Entries are moved one by one and ``folder`` itself stays (its owner, its mode, a shell
    standing in it); the entry ``marker`` goes out first and in last, so a folder that has it is
    whole. Only for a folder whose every entry the caller owns: the old entries are deleted."""
    folder = Path(folder).absolute()
    ensure_writable_dir(folder.parent)
    for stale in folder.parent.glob(f".{folder.name}.omslam-*"):  # what a killed replacement left
        shutil.rmtree(stale, ignore_errors=True)
    try:
        new = Path(tempfile.mkdtemp(prefix=f".{folder.name}.omslam-new-", dir=folder.parent))
    except OSError as exc:
        raise OmslamError(folder, f"output folder is not writable ({exc.strerror or exc})") from None
    try:
        yield new
        folder.mkdir(exist_ok=True)
        old = Path(tempfile.mkdtemp(prefix=f".{folder.name}.omslam-old-", dir=folder.parent))

        def marker_last(entries):
            return sorted(entries, key=lambda e: e.name == marker)

        for entry in marker_last(folder.iterdir())[::-1]:
            entry.rename(old / entry.name)
        for entry in marker_last(new.iterdir()):
            entry.rename(folder / entry.name)
        shutil.rmtree(old)
        _fsync(folder, directory=True)
    finally:
        shutil.rmtree(new, ignore_errors=True)


# The name atomic_path gives its temporary file: ".<name>.<8 random characters><suffix>".
_TEMPORARY = re.compile(r"\.(?P<name>.+)\.[a-z0-9_]{8}(?P<suffix>\.[^.]+)")


def is_temporary(path: Path) -> bool:
    """A file atomic_path left behind when its process was killed between writing and renaming."""
    m = _TEMPORARY.fullmatch(path.name)
    return m is not None and (m["suffix"] == ".tmp" or m["name"].endswith(m["suffix"]))


def remove_temporaries(folder: Path) -> list[Path]:
    """Delete what killed writers left in ``folder`` and below (only call it on omslam's own folders)."""
    removed = []
    for p in sorted(Path(folder).rglob(".*")):
        if p.is_file() and is_temporary(p):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def write_text(path: str | Path, text: str, durable: bool = True) -> None:
    with atomic_path(path, durable) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, obj: Any, durable: bool = True) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n", durable)


def ensure_writable_dir(path: str | Path) -> Path:
    """Create ``path`` if needed and prove it is writable, or raise a one-line error."""
    path = Path(path)
    if path.exists() and not path.is_dir():  # mkdir would say "File exists", which reads as a clash
        raise OmslamError(path, "is a file, not a folder; choose another output folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".omslam-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise OmslamError(path, f"output folder is not writable ({exc.strerror or exc})") from None
    return path


# Folders whose lock this process holds (the open file descriptor of the lock file).
_LOCKS: dict[Path, int] = {}
LOCK_FILE = ".omslam.lock"


def lock_folder(folder: str | Path) -> None:
    """Hold ``folder``'s lock until ``unlock_folder`` or the end of the process (a kill included:
    the system drops it), or raise if another process holds it: two runs writing into one folder
    leave one run's results under the other's record. Taking it again in this process is a no-op
    (a run that raised in the middle and is started again here)."""
    key = Path(folder).resolve()
    if key in _LOCKS:
        return
    fd = os.open(key / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OmslamError(
            folder, "another omslam process is writing into this folder; wait for it to finish or choose another folder"
        ) from None
    _LOCKS[key] = fd


def holds_lock(folder: str | Path) -> bool:
    return Path(folder).resolve() in _LOCKS


def unlock_folder(folder: str | Path) -> None:
    fd = _LOCKS.pop(Path(folder).resolve(), None)
    if fd is not None:
        os.close(fd)
