from __future__ import annotations

from pathlib import Path

import pytest

from mapkit.errors import MapkitError
from mapkit.workspace import WORKSPACE_FILE, load_workspace, record


def test_missing_file_is_empty(tmp_path: Path) -> None:
    ws = load_workspace(tmp_path)
    assert ws.map is None and ws.clean_map is None and ws.dataset is None and ws.model is None
    assert not (tmp_path / WORKSPACE_FILE).exists()


def test_record_and_reload_relative_paths(tmp_path: Path) -> None:
    (tmp_path / "maps").mkdir()
    record(tmp_path, map=tmp_path / "maps" / "a.yaml")
    ws = record(tmp_path, clean_map=tmp_path / "maps" / "a_clean.yaml")
    text = (tmp_path / WORKSPACE_FILE).read_text()
    assert "map: maps/a.yaml" in text and "clean_map: maps/a_clean.yaml" in text
    again = load_workspace(tmp_path)
    assert again.map == (tmp_path / "maps" / "a.yaml").resolve()
    assert again.clean_map == ws.clean_map


def test_paths_outside_are_absolute(tmp_path: Path) -> None:
    inner = tmp_path / "proj"
    inner.mkdir()
    record(inner, dataset=tmp_path / "data")
    assert str((tmp_path / "data").resolve()) in (inner / WORKSPACE_FILE).read_text()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("- a\n", "must be a YAML mapping"),
        ("colour: red\n", "unknown key 'colour'"),
        ("map: 3\n", "must be a path"),
    ],
)
def test_bad_project_file(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / WORKSPACE_FILE).write_text(text)
    with pytest.raises(MapkitError, match=message):
        load_workspace(tmp_path)
