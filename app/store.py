"""The model store: numbered, immutable profile versions with an atomically replaced ACTIVE file.

Layout (SPEC "Model store")::

    <root>/<profile>/<version>/   profile.json, alpha.onnx, modes.json, [q.json], report.json,
                                  checksums.json (sha256 of every other file)
    <root>/<profile>/ACTIVE       the active version number, one line
    <root>/<profile>/.lock        advisory lock file (flock) serialising writers

Crash safety: a version is written into ``.tmp-*`` inside the profile folder, every file and the
folder are fsynced, then the folder is renamed to its number (atomic on POSIX); ACTIVE is
replaced the same way. A crash at any moment leaves either the old or the new state, never a
partial version; stale ``.tmp-*`` folders are ignored by readers and swept by the next writer.
The store knows nothing of ONNX or HTTP: it moves bytes and validates names.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TypeVar

from app.errors import Conflict, InvalidParameter, ModelLoadError, NotFound, StoreWriteError
from app.formats._common import quoted

PROFILE_NAME = re.compile(r"^[a-z0-9][a-z0-9-]{0,62}$")
FILE_NAME = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,62}$")
CHECKSUMS = "checksums.json"
ACTIVE = "ACTIVE"
_TMP_PREFIX = ".tmp-"
T = TypeVar("T")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durable(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def parse_version(text: str | int) -> int:
    """A version number from user input; anything but a positive integer is refused."""
    if isinstance(text, int):
        value = text
    else:
        digits = text.strip()
        if not re.fullmatch(r"[0-9]{1,9}", digits):
            raise InvalidParameter(f"version must be a positive integer, got {quoted(text)}")
        # int() of the checked digits: str.strip() drops characters int() refuses ("\x1c1").
        value = int(digits)
    if value <= 0:
        raise InvalidParameter(f"version must be a positive integer, got {value}")
    return value


class ModelStore:
    """Versioned profile folders under ``root`` (see module docstring)."""

    def __init__(self, root: str | os.PathLike[str], *, lock_timeout_s: float = 30.0) -> None:
        self.root = Path(root)
        self.lock_timeout_s = lock_timeout_s

    # ---------------------------------------------------------------- reading
    def _profile_dir(self, name: str) -> Path:
        if not PROFILE_NAME.fullmatch(name):
            raise NotFound(
                f"unknown sensor profile {quoted(name)}; see GET /profiles for the list"
            )
        return self.root / name

    def profiles(self) -> list[str]:
        """Names of the profiles that have at least one version, sorted."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and PROFILE_NAME.fullmatch(p.name) and self.versions(p.name)
        )

    def versions(self, name: str) -> list[int]:
        """Published version numbers of ``name``, ascending ([] for an unknown profile)."""
        pdir = self._profile_dir(name)
        if not pdir.is_dir():
            return []
        return sorted(
            int(p.name)
            for p in pdir.iterdir()
            if p.is_dir() and re.fullmatch(r"[1-9][0-9]*", p.name)
        )

    def has_profile(self, name: str) -> bool:
        return PROFILE_NAME.fullmatch(name) is not None and bool(self.versions(name))

    def active_version(self, name: str) -> int | None:
        """The version named by ACTIVE, or None when the file is absent or unreadable."""
        path = self._profile_dir(name) / ACTIVE
        try:
            return parse_version(path.read_text().strip())
        except (OSError, InvalidParameter):
            return None

    def version_dir(self, name: str, version: int) -> Path:
        """Folder of an existing version; NotFound otherwise."""
        version = parse_version(version)
        path = self._profile_dir(name) / str(version)
        if not path.is_dir():
            if not self.has_profile(name):
                raise NotFound(f"unknown sensor profile {name!r}; see GET /profiles for the list")
            raise NotFound(
                f"profile {name!r} has no version {version}; versions: {self.versions(name)}"
            )
        return path

    def read_file(self, name: str, version: int, filename: str) -> bytes:
        """One file of a version, checked against the version's checksums (ModelLoadError)."""
        if not FILE_NAME.fullmatch(filename):
            raise NotFound(f"no file {filename!r} in a profile version")
        vdir = self.version_dir(name, version)
        sums = self.checksums(name, version)
        path = vdir / filename
        if filename not in sums and filename != CHECKSUMS:
            raise NotFound(f"profile {name!r} version {version} has no file {filename!r}")
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ModelLoadError(
                f"{name} v{version}: cannot read {filename}: {exc.strerror}"
            ) from exc
        if filename != CHECKSUMS and hashlib.sha256(data).hexdigest() != sums[filename]:
            raise ModelLoadError(f"{name} v{version}: {filename} does not match its checksum")
        return data

    def checksums(self, name: str, version: int) -> dict[str, str]:
        """filename -> sha256 hex of a version (ModelLoadError when missing or corrupt)."""
        path = self.version_dir(name, version) / CHECKSUMS
        try:
            sums = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ModelLoadError(f"{name} v{version}: {CHECKSUMS} missing or unreadable") from exc
        if not isinstance(sums, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in sums.items()
        ):
            raise ModelLoadError(f"{name} v{version}: {CHECKSUMS} is malformed")
        return sums

    def verify(self, name: str, version: int) -> dict[str, bytes]:
        """All files of a version after checking every checksum: filename -> bytes."""
        return {f: self.read_file(name, version, f) for f in self.checksums(name, version)}

    # ---------------------------------------------------------------- writing
    @contextlib.contextmanager
    def lock(self, name: str, *, timeout_s: float | None = None) -> Iterator[None]:
        """Exclusive writer lock on one profile (flock: released by the kernel if we die).

        Waits up to ``timeout_s`` (default: the store's) and raises Conflict after that.
        """
        pdir = self._profile_dir(name)
        try:
            pdir.mkdir(parents=True, exist_ok=True)
            fd = os.open(pdir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreWriteError(f"the model store is not writable: {exc.strerror}") from exc
        deadline = time.monotonic() + (self.lock_timeout_s if timeout_s is None else timeout_s)
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        raise Conflict(
                            f"another calibration of {name!r} is being published; retry later"
                        ) from None
                    time.sleep(0.05)
            yield
        finally:
            os.close(fd)  # closing releases the flock

    def publish(self, name: str, files: Mapping[str, bytes], *, activate: bool = False,
                new_profile: bool = False) -> int:
        """Write a new immutable version of ``name`` and return its number.

        ``files`` maps file names to contents (``checksums.json`` is added). With ``activate``
        the new version also becomes ACTIVE, under the same lock. With ``new_profile`` the
        profile must not exist yet (Conflict otherwise, checked under the lock, so two
        concurrent registrations of one name cannot both succeed).
        Raises StoreWriteError when the disk refuses; nothing partial is left visible.
        """
        for fname in files:
            if not FILE_NAME.fullmatch(fname) or fname == CHECKSUMS:
                raise InvalidParameter(f"invalid file name in a profile version: {fname!r}")
        with self.lock(name):
            pdir = self._profile_dir(name)
            self._sweep_tmp(pdir)
            if new_profile and self.versions(name):
                raise Conflict(f"a profile named {name!r} already exists; choose another name")
            tmp = pdir / f"{_TMP_PREFIX}{uuid.uuid4().hex}"
            try:
                tmp.mkdir()
                sums = {}
                for fname, data in files.items():
                    _write_durable(tmp / fname, data)
                    sums[fname] = hashlib.sha256(data).hexdigest()
                _write_durable(tmp / CHECKSUMS, json.dumps(sums, indent=2, sort_keys=True).encode())
                _fsync_dir(tmp)
                version = max(self.versions(name), default=0) + 1
                # A new profile's ACTIVE is written before its first version appears: a crash
                # between the two leaves no version, i.e. no profile (listed, served or
                # blocking /readyz), and the registration can simply be made again. Written
                # after, a crash left a profile with no active version: /readyz 503 on every
                # replica and the name taken, until an operator activated it by hand.
                first = activate and version == 1
                if first:
                    self._write_active(pdir, version)
                os.rename(tmp, pdir / str(version))
                _fsync_dir(pdir)
            except OSError as exc:
                shutil.rmtree(tmp, ignore_errors=True)
                reason = os.strerror(exc.errno) if exc.errno else str(exc)
                raise StoreWriteError(
                    f"could not write a new version of {name!r} to the model store ({reason}); "
                    "nothing was changed"
                ) from exc
            if activate and not first:
                self._write_active(pdir, version)
            return version

    def set_active(self, name: str, version: int,
                   then: Callable[[], T] | None = None) -> T | None:
        """Make an existing, checksum-valid version ACTIVE (atomic replace); ``then()``, when
        given, runs before the profile's lock is released and its result is returned: what it
        reads of ACTIVE is this write, whatever other processes activate meanwhile."""
        self.verify(name, version)
        with self.lock(name):
            self._write_active(self._profile_dir(name), parse_version(version))
            return then() if then is not None else None

    def _write_active(self, pdir: Path, version: int) -> None:
        tmp = pdir / f"{_TMP_PREFIX}{ACTIVE}-{uuid.uuid4().hex}"
        try:
            _write_durable(tmp, f"{version}\n".encode())
            os.replace(tmp, pdir / ACTIVE)
            _fsync_dir(pdir)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise StoreWriteError(
                f"could not update the active version of {pdir.name!r} "
                f"({os.strerror(exc.errno or errno.EIO)}); the previous one stays active"
            ) from exc

    @staticmethod
    def _sweep_tmp(pdir: Path) -> None:
        """Remove leftovers of writers that died mid-publish (we hold the lock)."""
        for p in pdir.glob(f"{_TMP_PREFIX}*"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    p.unlink()
