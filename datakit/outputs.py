"""The rules every command that writes follows: never write where its input lies, never write through a link,
never delete what it did not write.

A command checks its output against its inputs with :func:`check_apart` before touching anything,
and removes only files it can prove it wrote: files listed in its own index or journal, under its
own names (``docs/architecture.md`` § Outputs). Anything else found where it would write is
reported with :func:`refuse_foreign` and left alone. Every file is written through :func:`atomic_path`
(or :func:`write_atomic`): under :func:`temp_name` in the same folder, created exclusively without
following a link, then renamed over the target — a reader sees the old or the new file, and a symbolic
link planted at the target's name is replaced, never written through.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Mapping

from datakit.errors import ConfigError, OutputNotWritableError, RunLockedError

__all__ = ["check_apart", "refuse_foreign", "output_lock", "fsync_dir", "LOCK_FILE", "TMP_SUFFIX", "TMP_RE",
           "temp_name", "temporaries", "create_temp", "atomic_path", "write_atomic", "append_bytes", "is_link",
           "remove_own", "write_failures"]

LOCK_FILE = ".datakit.lock"     # in an output folder while a command writes it; holds the writer's pid
TMP_SUFFIX = ".partial"         # ``<name>.<pid>.partial``: a file being written; its owner removes leftovers
TMP_RE = re.compile(r".+\.\d+\.partial")   # every temporary name :func:`temp_name` gives

try:
    import fcntl
except ImportError:             # pragma: no cover - not POSIX: no locking, as before
    fcntl = None  # type: ignore[assignment]


def _resolved(p: Path) -> Path:
    return Path(p).expanduser().resolve(strict=False)


def check_apart(output: Path, inputs: Mapping[str, Path], option: str = "--out") -> None:
    """Refuse an output that is, contains, or lies inside any input (symbolic links followed).

    Args:
        output: the folder (or file) the command writes.
        inputs: what it reads, by how the user named it (``{"the raw input": raw}``).
        option: the option that chose the output, for the message.

    Raises:
        ConfigError: the output and an input overlap; the message says how and what to do.
    """
    out = _resolved(output)
    for what, path in inputs.items():
        src = _resolved(path)
        if out == src:
            how = f"{option} {output} is {what} itself"
        elif src in out.parents:
            how = f"{option} {output} lies inside {what} {path}: the input would then hold the output"
        elif out in src.parents:
            how = f"{what} {path} lies inside {option} {output}: writing there could replace the input"
        else:
            continue
        raise ConfigError(f"{how}; choose an {option} outside {what} (e.g. a sibling folder)")


def refuse_foreign(where: Path, foreign: Iterable[Path], action: str) -> None:
    """Raise if ``foreign`` (files datakit did not write, found where it would write) is not empty.

    Args:
        where: the output folder, for the message.
        foreign: the files found; nothing is done to them.
        action: what datakit was about to do, e.g. ``"replace the dataset"``.

    Raises:
        OutputNotWritableError: naming how many there are and the first few.
    """
    found = sorted(foreign)
    if found:
        names = ", ".join(str(p) for p in found[:3]) + (" …" if len(found) > 3 else "")
        raise OutputNotWritableError(f"{where}: refusing to {action}: it holds {len(found)} file(s) datakit did not "
                                     f"write ({names}); move them elsewhere or choose another output")


@contextmanager
def output_lock(folder: Path, command: str) -> Iterator[Path]:
    """Hold an exclusive lock on an output folder while ``command`` writes it.

    ``folder/.datakit.lock`` is locked with ``fcntl.flock`` (released by the kernel even when the
    process is killed) and holds the holder's pid and command. A second writer of the same
    folder — two ``datakit ingest --resume`` at once — fails at once instead of interleaving
    shards. The file is removed on release.

    Raises:
        RunLockedError: another process holds the lock; the message names its pid.
        OutputNotWritableError: the lock file cannot be created.
    """
    path = Path(folder) / LOCK_FILE
    if fcntl is None:               # pragma: no cover
        yield path
        return
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise OutputNotWritableError(f"{folder}: cannot create the lock file {LOCK_FILE} ({e.strerror or e}); "
                                         f"choose a writable output") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown pid"
            os.close(fd)
            raise RunLockedError(f"{folder}: another datakit run holds its lock ({holder}); wait for it to "
                                 f"finish (or stop it) and run again — two runs must not write one output") from None
        try:           # the file we locked must still be the one at the path (a finishing run removes it)
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, datakit {command}".encode(), 0)
        yield path
    finally:
        try:
            os.unlink(path)       # while still locked: a waiting run then locks a fresh file
        except OSError:
            pass
        os.close(fd)


def fsync_dir(folder: Path) -> None:
    """Make the renames and creations in ``folder`` durable (a no-op where a directory cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_name(path: Path) -> Path:
    """Where a file is written before its rename: ``<name>.<pid>.partial`` beside it (one per process)."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}{TMP_SUFFIX}")


def temporaries(path: Path) -> list[Path]:
    """The leftovers of killed writers of ``path`` (its :func:`temp_name` of any pid, and the older
    pid-less ``<name>.partial``), links included, sorted."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    prefix = path.name + "."
    return sorted(p for p in path.parent.iterdir()
                  if p.name == path.name + TMP_SUFFIX
                  or (p.name.startswith(prefix) and TMP_RE.fullmatch(p.name)
                      and p.name[len(prefix):-len(TMP_SUFFIX)].isdigit()))


def create_temp(path: Path) -> Path:
    """Create ``path``'s :func:`temp_name` empty and exclusively, without following a link (a leftover of a
    killed writer with the same pid, or a link planted there, is removed first); return it."""
    tmp = temp_name(path)
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    os.close(os.open(tmp, flags, 0o644))
    return tmp


@contextmanager
def atomic_path(path: Path, fsync: bool = True) -> Iterator[Path]:
    """Yield the temporary path to write ``path`` under; on success it is renamed over ``path``.

    The temporary name is created empty and exclusively, without following a link (a leftover of a
    killed writer with the same pid, or a link planted there, is removed first), so whatever the
    caller opens it with writes a new file. On an exception the temporary file is removed and
    ``path`` is untouched.

    Args:
        path: the target; a file or a symbolic link at that name is replaced, never written into.
        fsync: flush the written file to disk before the rename.
    """
    path = Path(path)
    tmp = create_temp(path)
    try:
        yield tmp
        if os.path.islink(tmp):      # the caller's writer must have written the file itself, not a link
            raise OutputNotWritableError(f"{tmp}: became a symbolic link while being written; not renamed")
        if fsync:
            fd = os.open(tmp, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_atomic(path: Path, data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_path`."""
    with atomic_path(path, fsync) as tmp:
        fd = os.open(tmp, os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)


def append_bytes(path: Path, data: bytes) -> None:
    """Append ``data`` to the file datakit keeps at ``path`` (created if absent), never through a link.

    A log that grows line by line (``metrics.jsonl``) cannot be replaced whole at every line; it is opened
    with ``O_APPEND | O_NOFOLLOW`` instead, so a link planted at its name is refused, not written into.

    Raises:
        OutputNotWritableError: ``path`` is a symbolic link, a FIFO, a device or a folder.
        OSError: the file cannot be written (disk full, …).
    """
    path = Path(path)
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) \
        | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as e:
        if e.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO) or os.path.islink(path):
            raise OutputNotWritableError(f"{path}: is a symbolic link or not a regular file; datakit never writes "
                                         f"through a link — move it away and rerun") from e
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OutputNotWritableError(f"{path}: not a regular file (a FIFO or device); move it away and rerun")
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


def is_link(path: Path) -> bool:
    """True when ``path`` itself is a symbolic link (whatever it points at, or if it dangles)."""
    return os.path.islink(path)


def remove_own(path: Path) -> bool:
    """Delete a file or folder datakit wrote, never following a link: a link found at ``path`` is left alone.

    A folder is removed with everything in it, links inside it removed as links (their targets untouched).
    The caller has already proved that ``path`` is its own (its index, journal or names; see the module).

    Returns:
        True when something was removed.
    """
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if stat.S_ISLNK(st.st_mode):
        return False
    if stat.S_ISDIR(st.st_mode):
        shutil.rmtree(path)
    else:
        os.unlink(path)
    return True


@contextmanager
def write_failures(out: Path, what: str, then: str) -> Iterator[None]:
    """Turn a failed write (disk full, quota, permissions) into one line saying what failed and how to go on.

    Every command that writes says the same as ingest: ``OUT: writing <what> failed (No space left on device:
    FILE); free space or fix the output, then <then>``. Errors datakit raises on purpose pass unchanged.

    Args:
        out: the output folder.
        what: what was being written (``"the cache"``).
        then: how to continue (``"rerun the same command: finished shards are kept"``).
    """
    from datakit.errors import DatakitError

    try:
        yield
    except DatakitError:
        raise
    except OSError as e:
        raise OutputNotWritableError(f"{out}: writing {what} failed ({e.strerror or e}"
                                     f"{': ' + str(e.filename) if e.filename else ''}); free space or fix the "
                                     f"output, then {then}") from e
