"""A configuration's files are the ones beside it: ``[admin.vision] colour_model`` relative to
the file that names it, wherever the command runs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from administrator.config import files_beside, load_admin_config
from deploy.run.config import read_run_config
from shared.errors import ConfigError


def test_a_relative_colour_model_is_read_beside_its_vision_file(tmp_path: Path, monkeypatch) -> None:
    folder = tmp_path / "lab"
    folder.mkdir()
    (folder / "vision.toml").write_text('[admin.vision]\ncolour_model = "colours.json"\n')
    monkeypatch.chdir(tmp_path)  # elsewhere: the file still means lab/colours.json
    assert load_admin_config(folder / "vision.toml").vision.colour_model == str(folder / "colours.json")
    (folder / "run.toml").write_text('[admin.vision]\ncolour_model = "sub/colours.json"\n')
    cfg = read_run_config(folder / "run.toml")
    assert cfg.admin.vision.colour_model == str(folder / "sub" / "colours.json")


def test_absolute_and_unset_files_are_left_as_they_are(tmp_path: Path) -> None:
    table = {"vision": {"colour_model": "/data/colours.json"}, "palette": {"robots": 3}}
    assert files_beside(table, tmp_path) == table
    assert files_beside({"vision": {"colour_model": ""}}, tmp_path) == {"vision": {"colour_model": ""}}
    assert files_beside({}, tmp_path) == {}
    home = files_beside({"vision": {"colour_model": "~/colours.json"}}, tmp_path)
    assert home["vision"]["colour_model"] == os.path.expanduser("~/colours.json")


def test_a_bad_vision_file_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_admin_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[admin\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_admin_config(tmp_path / "bad.toml")
    (tmp_path / "typo.toml").write_text("[admin.vision]\ncolour_modle = 'x'\n")
    with pytest.raises(ConfigError, match="colour_modle"):
        load_admin_config(tmp_path / "typo.toml")


def test_every_configuration_reader_names_the_file_and_what_is_wrong(tmp_path: Path) -> None:
    from shared.config import read_toml

    (tmp_path / "bad.toml").write_text("x = [\n")
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe\x00")
    cases = {
        tmp_path / "missing.toml": "missing.toml: no such markers file",
        tmp_path / "bad.toml": "bad.toml: not valid TOML",
        tmp_path / "binary.toml": "binary.toml: not text",
        tmp_path: "a folder, not a markers file",
    }
    for path, words in cases.items():
        with pytest.raises(ConfigError, match=words):
            read_toml(path, "markers file")
