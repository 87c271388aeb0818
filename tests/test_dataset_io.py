"""`atomic_output_dir`: a new output appears whole or not at all, and replaces an old one only when asked."""

from __future__ import annotations

import logging

import pytest

from lerobot_wcm.data.dataset_io import atomic_output_dir


def _write(out, text: str, fail: bool = False) -> None:
    with atomic_output_dir(out, overwrite=True) as work:
        work.mkdir()
        (work / "f.txt").write_text(text)
        if fail:
            raise RuntimeError("crash midway")


def test_overwrite_replaces_only_a_complete_output(tmp_path):
    out = tmp_path / "out"
    _write(out, "old")
    with pytest.raises(RuntimeError, match="crash midway"):
        _write(out, "new", fail=True)
    assert (out / "f.txt").read_text() == "old"  # a failed rewrite keeps the old output
    _write(out, "new")
    assert (out / "f.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging or old copy left


def test_without_overwrite_an_existing_output_is_refused(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(FileExistsError, match="already exists"), atomic_output_dir(tmp_path / "out"):
        pass


def test_a_stale_staging_folder_is_reported(tmp_path, caplog):
    (tmp_path / ".out.tmp-abc").mkdir()  # what a SIGKILLed writer leaves
    with caplog.at_level(logging.WARNING), atomic_output_dir(tmp_path / "out") as work:
        work.mkdir()
    assert "interrupted write" in caplog.text and ".out.tmp-abc" in caplog.text
