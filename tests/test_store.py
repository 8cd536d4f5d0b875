"""ModelStore: immutable numbered versions, atomic ACTIVE, locking, corruption and disk faults."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from app.errors import Conflict, InvalidParameter, ModelLoadError, NotFound, StoreWriteError
from app.store import ModelStore, parse_version

FILES = {"profile.json": b'{"a": 1}', "modes.json": b"{}"}


def test_publish_numbers_versions_and_writes_checksums(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    assert store.publish("ouster-os1-64", FILES) == 1
    assert store.publish("ouster-os1-64", FILES, activate=True) == 2
    assert store.versions("ouster-os1-64") == [1, 2]
    assert store.active_version("ouster-os1-64") == 2
    assert store.profiles() == ["ouster-os1-64"]
    assert store.verify("ouster-os1-64", 1) == FILES
    assert set(store.checksums("ouster-os1-64", 2)) == set(FILES)


def test_set_active_rolls_back_and_refuses_unknown(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    store.publish("p", FILES, activate=True)
    store.publish("p", FILES, activate=True)
    store.set_active("p", 1)
    assert store.active_version("p") == 1
    with pytest.raises(NotFound):
        store.set_active("p", 3)
    with pytest.raises(NotFound):
        store.set_active("unknown", 1)


@pytest.mark.parametrize("name", ["../etc", "a/b", "%2F", "A", "", ".hidden", "x" * 80])
def test_profile_names_cannot_escape_the_store(tmp_path: Path, name: str) -> None:
    store = ModelStore(tmp_path)
    with pytest.raises(NotFound):
        store.version_dir(name, 1)
    with pytest.raises(NotFound):
        store.publish(name, FILES)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text", ["0", "-1", "1.5", "../1", "abc", "", "1e3", "9999999999"])
def test_versions_must_be_positive_integers(text: str) -> None:
    with pytest.raises(InvalidParameter):
        parse_version(text)


@pytest.mark.parametrize("text", [" 7", "7\n", "\x1c7", "7\x1f", "\u20077"])
def test_versions_around_whitespace_python_strips_parse(text: str) -> None:
    """str.strip() removes characters int() refuses (found by the schema fuzzing: "\x1c1")."""
    assert parse_version(text) == 7


def test_corrupt_file_is_detected(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    store.publish("p", FILES, activate=True)
    (tmp_path / "p" / "1" / "modes.json").write_bytes(b"{tampered}")
    with pytest.raises(ModelLoadError, match="checksum"):
        store.verify("p", 1)
    (tmp_path / "p" / "1" / "checksums.json").unlink()
    with pytest.raises(ModelLoadError):
        store.verify("p", 1)


def test_stale_temp_folders_are_invisible_and_swept(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    store.publish("p", FILES, activate=True)
    stale = tmp_path / "p" / ".tmp-deadbeef"
    stale.mkdir()
    (stale / "profile.json").write_bytes(b"partial")
    assert store.versions("p") == [1]
    store.publish("p", FILES)
    assert not stale.exists()
    assert store.versions("p") == [1, 2]


def test_lock_conflict_after_timeout(tmp_path: Path) -> None:
    store = ModelStore(tmp_path, lock_timeout_s=0.2)
    held = threading.Event()
    release = threading.Event()

    def holder() -> None:
        with store.lock("p"):
            held.set()
            release.wait(5)

    t = threading.Thread(target=holder)
    t.start()
    held.wait(5)
    try:
        with pytest.raises(Conflict):
            store.publish("p", FILES)
    finally:
        release.set()
        t.join()
    assert store.publish("p", FILES) == 1


def test_concurrent_publishes_get_distinct_versions(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    results: list[int] = []

    def worker() -> None:
        results.append(store.publish("p", FILES))

    threads = [threading.Thread(target=worker) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [1, 2, 3, 4, 5, 6]
    assert all(store.verify("p", v) == FILES for v in results)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_disk_is_a_clean_store_error(tmp_path: Path) -> None:  # pragma: no cover
    store = ModelStore(tmp_path)
    store.publish("p", FILES, activate=True)
    (tmp_path / "p").chmod(0o500)
    try:
        with pytest.raises(StoreWriteError):
            store.publish("p", FILES)
    finally:
        (tmp_path / "p").chmod(0o700)


def test_disk_refusing_writes_leaves_store_unchanged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = ModelStore(tmp_path)
    store.publish("p", FILES, activate=True)
    import app.store as store_mod

    def refuse(path: Path, data: bytes) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store_mod, "_write_durable", refuse)
    with pytest.raises(StoreWriteError, match="No space left"):
        store.publish("p", FILES, activate=True)
    monkeypatch.undo()
    assert store.versions("p") == [1]
    assert store.active_version("p") == 1
    assert [p.name for p in (tmp_path / "p").iterdir() if p.name.startswith(".tmp")] == []


class _Crash(BaseException):
    """The process dying at this point (nothing after it runs, no cleanup handler either)."""


@pytest.mark.parametrize("new_profile", [True, False])
def test_a_crash_while_a_new_profile_is_published_leaves_no_profile(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, new_profile: bool
) -> None:
    """Killed after the first version was renamed in and before ACTIVE was written, a
    registration left a profile without an active version: /readyz 503 on every replica and
    the name taken (409) until an operator activated it by hand (audit). Now ACTIVE comes
    first: a crash before the version appears leaves no profile, and the same registration
    succeeds when made again."""
    import app.store as store_mod

    store = ModelStore(tmp_path)

    def crash(self: ModelStore, pdir: Path, version: int) -> None:
        raise _Crash  # dies while writing ACTIVE (before: just after the version appeared)

    monkeypatch.setattr(store_mod.ModelStore, "_write_active", crash)
    with pytest.raises(_Crash):
        store.publish("p", FILES, activate=True, new_profile=new_profile)
    monkeypatch.undo()
    again = ModelStore(tmp_path)  # the restarted service
    assert again.profiles() == [] and not again.has_profile("p")
    assert again.publish("p", FILES, activate=True, new_profile=new_profile) == 1
    assert again.active_version("p") == 1 and again.verify("p", 1)


def test_a_crash_before_a_refit_is_activated_keeps_the_previous_version(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = ModelStore(tmp_path)
    store.publish("p", FILES, activate=True)
    import app.store as store_mod

    def crash(self: ModelStore, pdir: Path, version: int) -> None:
        raise _Crash

    monkeypatch.setattr(store_mod.ModelStore, "_write_active", crash)
    with pytest.raises(_Crash):
        store.publish("p", FILES, activate=True)
    monkeypatch.undo()
    assert store.versions("p") == [1, 2] and store.active_version("p") == 1
