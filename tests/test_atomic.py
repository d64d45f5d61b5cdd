"""Atomic writes: permissions as the umask gives them, output folders checked before the work."""

from __future__ import annotations

import os
import stat

import pytest

from dimctrl import atomic
from dimctrl.errors import DimctrlError


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_written_files_get_the_permissions_the_umask_gives(mask, tmp_path):
    old = os.umask(mask)
    try:
        atomic.write_text(tmp_path / "a.txt", "a")
        atomic.write_json(tmp_path / "b.json", {"b": 1})
        plain = tmp_path / "plain.txt"
        plain.write_text("c")  # what open() gives a new file under the same umask
    finally:
        os.umask(old)
    for name in ("a.txt", "b.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o666 & ~mask


def test_a_folder_for_output_is_checked_without_being_created(tmp_path):
    assert atomic.prepare_folder(tmp_path / "new" / "out") == tmp_path / "new" / "out"
    assert not (tmp_path / "new" / "out").exists() and (tmp_path / "new").is_dir()  # parents only
    (tmp_path / "a-file").write_text("x")
    with pytest.raises(DimctrlError, match="is a file"):
        atomic.prepare_folder(tmp_path / "a-file")
    with pytest.raises(DimctrlError, match="cannot write there"):
        atomic.prepare_folder(tmp_path / "a-file" / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "new"]  # no probe left behind


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(DimctrlError, match="cannot write there"):
            atomic.prepare_folder(ro)
        with pytest.raises(DimctrlError, match="cannot write there"):
            atomic.prepare_folder(ro / "out")
    finally:
        ro.chmod(0o755)
