"""Atomic outputs: an interrupted write leaves the old file intact and no temporary behind."""

import pytest

from physmani_ms.atomic_io import atomic_path, write_text_atomic


def test_write_replaces_the_file(tmp_path):
    target = tmp_path / "sub" / "table.md"
    write_text_atomic(target, "old")
    write_text_atomic(target, "new")
    assert target.read_text() == "new"
    assert [p.name for p in target.parent.iterdir()] == ["table.md"]


def test_interrupted_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "table.md"
    write_text_atomic(target, "old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_text("half a tab")
            raise KeyboardInterrupt
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.md"]
