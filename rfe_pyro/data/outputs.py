"""Output folders that never lose a user's files.

Every command that writes a folder (a dataset, a run, an evaluation, a reference, a demo)
goes through :func:`building`:

1. the target is checked before any work starts: an existing file, a non-empty folder that
   is not this command's own kind of output (recognized by its ``manifest.json``), an earlier
   output of the same kind without ``force``, or a parent folder that cannot be written are
   refused with one line that names what is there and a path to use instead;
2. a lock file beside the target makes a second concurrent writer fail at once, naming the
   first: at the check before any work (a look that writes nothing) and again when it
   starts to write;
3. the output is built in a hidden folder beside the target and swapped in by rename only
   when it is complete, with its manifest (kind, SHA-256 and size of every file), so a
   failure at any point leaves the previous output intact and loadable.

Files get the usual modes (0644 and 0755 under the default umask), not the 0600 of
temporary files.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["OutputError", "MANIFEST", "KINDS", "output_kind", "check_target", "building",
           "final_path", "write_manifest", "file_record", "sha256_file", "lock", "fix_modes",
           "ordinary_mode", "stray_files", "listing_output"]

MANIFEST = "manifest.json"
MANIFEST_VERSION = 2
KINDS = ("dataset", "run", "evaluation", "reference", "demo")

#: the folders being built in this process and where each goes when complete, innermost last
_BUILDING: list[tuple[Path, Path]] = []


class OutputError(ValueError):
    """An output path that cannot be written without losing or mixing files."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_record(path: str | Path) -> dict:
    """SHA-256 and size of one file, as manifests and run configs store them."""
    path = Path(path)
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def output_kind(path: str | Path) -> str | None:
    """The kind of rfe output a folder holds, from its manifest; None if it is not one."""
    mf = Path(path) / MANIFEST
    if not mf.is_file():
        return None
    try:
        data = json.loads(mf.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if isinstance(data, dict) and data.get("kind") in KINDS:
        return str(data["kind"])
    return None


def _manifest_files(folder: Path) -> set[str] | None:
    """The files an rfe output folder's manifest lists (relative, with '/'), and the
    manifest itself; None where ``folder`` is not an rfe output."""
    if output_kind(folder) is None:
        return None
    try:
        files = json.loads((folder / MANIFEST).read_text()).get("files", {})
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return None
    return {*files, MANIFEST} if isinstance(files, dict) else {MANIFEST}


def _rfe_leftover(name: str) -> bool:
    """A lock, or a folder being built or replaced, that an rfe command left (it was
    stopped by SIGKILL or a power cut): its own, never a user's."""
    return name.startswith(".") and (name.endswith(".lock") or ".building-" in name
                                     or ".old-" in name)


def stray_files(root: str | Path) -> list[str]:
    """The files below the rfe output folder ``root`` that neither its manifest nor the
    manifest of an output nested in it lists: files a user put there, which replacing the
    folder would delete (relative paths, sorted)."""
    root = Path(root)
    found: list[str] = []

    def walk(folder: Path, listed: set[str]) -> None:
        own = _manifest_files(folder)
        if own is not None:
            listed = listed | own
        for p in sorted(folder.iterdir()):
            if _rfe_leftover(p.name):
                continue
            if p.is_dir() and not p.is_symlink():
                walk(p, {x.split("/", 1)[1] for x in listed if x.startswith(p.name + "/")})
            elif p.name not in listed:
                found.append(p.relative_to(root).as_posix())

    walk(root, set())
    return found


def listing_output(path: str | Path) -> tuple[Path, str] | None:
    """The rfe output folder whose manifest lists the file ``path`` (or whose manifest it
    is), and its kind: a file that writing would break that output with (its hashes no
    longer match, so it no longer loads); None where no output lists it."""
    path = _absolute(path)
    for folder in path.parents:
        files = _manifest_files(folder)
        if files is not None and path.relative_to(folder).as_posix() in files:
            return folder, str(output_kind(folder))
    return None


def _absolute(path: str | Path) -> Path:
    """An absolute path without '.' or '..' parts (so ``--out .`` has a name)."""
    return Path(os.path.abspath(path))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def ordinary_mode(path: str | Path) -> None:
    """Give a file built beside its target the mode an ordinary write would (0666 less the
    umask; a temporary file is 0600, which would keep others on a shared machine out)."""
    os.chmod(path, 0o666 & ~_umask())


def fix_modes(root: str | Path) -> None:
    """Give a built tree the modes an ordinary write would (temporary files are 0600)."""
    mask = _umask()
    root = Path(root)
    for dirpath, _dirs, files in os.walk(root):
        os.chmod(dirpath, 0o777 & ~mask)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o666 & ~mask)


def _suggest(path: Path) -> Path:
    for i in range(2, 1000):
        cand = path.with_name(f"{path.name}-{i}")
        if not cand.exists():
            return cand
    return path.with_name(f"{path.name}-new")


def _listing(path: Path, most: int = 4) -> str:
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    more = f" and {len(names) - most} more" if len(names) > most else ""
    return ", ".join(names[:most]) + more


def check_target(path: str | Path, kind: str, force: bool = False) -> None:
    """Refuse a target that would lose or mix files, or that another process is writing now
    (so that a command fails before its work, not after it); check that it can be written."""
    path = _absolute(path)
    if (holder := _writer(path)) is not None:
        raise _busy(path, holder)
    _check_contents(path, kind, force)


def _check_contents(path: Path, kind: str, force: bool) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: is an existing file, not a folder; give a folder path for "
                          f"the {kind}, e.g. {_suggest(path)}")
    if path.is_dir() and any(path.iterdir()):
        found = output_kind(path)
        if found != kind:
            what = f"an rfe {found}" if found else "files that are not an rfe output"
            raise OutputError(f"{path}: not empty and holds {what} ({_listing(path)}); it is "
                              f"left untouched. Give a new folder for the {kind}, e.g. "
                              f"{_suggest(path)}")
        if not force:
            raise OutputError(f"{path}: holds an earlier {kind}; pass --force to replace it "
                              f"(it stays intact until the new one is complete), or give a "
                              f"new folder, e.g. {_suggest(path)}")
        if strays := stray_files(path):
            # the folder is replaced whole: what no rfe command wrote there would go with it
            shown = ", ".join(strays[:3]) + (f" and {len(strays) - 3} more"
                                             if len(strays) > 3 else "")
            raise OutputError(f"{path}: the earlier {kind} holds files no rfe command wrote "
                              f"there ({shown}), which replacing it would delete; move them "
                              f"out first, or give a new folder, e.g. {_suggest(path)}")
    parent = _existing_parent(path)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot write in {parent} (permission denied); choose a "
                          "folder you can write")


def _existing_parent(path: Path) -> Path:
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{path}: {parent} is a file, not a folder")
    return parent


def _lock_file(path: Path) -> Path:
    return path.parent / f".{path.name}.lock"


def _busy(path: Path, holder: str) -> OutputError:
    return OutputError(f"{path}: {holder} is writing it now; wait for it to finish or choose "
                       "another folder")


def _holder(fd: int) -> str:
    """What the lock's holder wrote in its lock file: the command and its pid."""
    return os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"


def _writer(path: Path) -> str | None:
    """Who holds ``path``'s lock now (what it wrote in the lock file), or None. Only looks:
    creates no file, and takes no lock that it does not give back at once."""
    try:
        fd = os.open(_lock_file(path), os.O_RDONLY)
    except OSError:  # no lock file (nobody ever wrote here), or one we may not read
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # fails while a writer holds it
        except BlockingIOError:
            return _holder(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextmanager
def lock(path: str | Path, what: str = "rfe") -> Iterator[None]:
    """An exclusive lock on ``path`` (a file ``.NAME.lock`` beside it); a second holder fails
    at once with a message naming the first."""
    path = _absolute(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lf = _lock_file(path)
    fd = os.open(lf, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _busy(path, _holder(fd)) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{what} (pid {os.getpid()})".encode(), 0)
        try:
            yield
        finally:
            try:
                lf.unlink()
            except FileNotFoundError:
                pass
    finally:
        os.close(fd)


def write_manifest(root: str | Path, kind: str, skip: Iterable[str] = ()) -> dict:
    """Write ``root/manifest.json``: the kind and every file below ``root`` (subfolders
    named in ``skip`` excepted) with SHA-256 and size."""
    root = Path(root)
    skip = set(skip)
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_dir() or rel.parts[0] in skip or rel.as_posix() == MANIFEST:
            continue
        files[rel.as_posix()] = file_record(p)
    manifest = {"kind": kind, "manifest_version": MANIFEST_VERSION, "files": files}
    (root / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


@contextmanager
def building(path: str | Path, kind: str, force: bool = False, *,
             command: str = "rfe") -> Iterator[Path]:
    """Build an output of ``kind`` for ``path``: yields a fresh hidden folder beside it; on
    success writes the manifest and swaps it in by rename; on any failure removes it and
    leaves ``path`` as it was. A replaced output goes whole (a retrained run keeps no stale
    ``eval/`` or ``reference/``)."""
    path = _absolute(path)
    check_target(path, kind, force)
    with lock(path, command):
        _check_contents(path, kind, force)  # again, now that no one else is writing
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.building-", dir=path.parent))
        _BUILDING.append((tmp, path))
        try:
            yield tmp
            write_manifest(tmp, kind)
            fix_modes(tmp)
            _swap(tmp, path)
        finally:
            _BUILDING.remove((tmp, path))
            shutil.rmtree(tmp, ignore_errors=True)


def final_path(path: str | Path) -> Path:
    """Where ``path`` will be once the folders being built around it are complete: a record
    written inside an output under construction (e.g. the data path in the run that
    ``rfe demo`` trains in its own folder) names the place that will exist, not the hidden
    one that goes away. Paths outside every such folder come back absolute, as they are."""
    path = _absolute(path)
    for tmp, final in reversed(_BUILDING):
        if path == tmp or tmp in path.parents:
            path = final / path.relative_to(tmp)
    return path


def _swap(new: Path, target: Path) -> None:
    """Put ``new`` at ``target``: the old folder is renamed aside first and deleted only
    after the new one is in place (a folder cannot be renamed onto a non-empty one)."""
    if not target.exists():
        new.rename(target)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
    old.rmdir()
    target.rename(old)
    try:
        new.rename(target)
    except BaseException:
        old.rename(target)
        raise
    shutil.rmtree(old, ignore_errors=True)
