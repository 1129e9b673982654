"""The built-in configs (`ofmpnet.configs`) by name: every command's config, task and metadata flags find them,
a path wins over a name, `extends` follows names, an unknown name lists the close ones, and `ofmpnet configs`
lists them and prints each resolved so that the printed text loads to the same config."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from ofmpnet import configs
from ofmpnet.cli import main
from ofmpnet.errors import ConfigError
from ofmpnet.models.base import feature_config_for
from ofmpnet.run_config import load_run_config
from ofmpnet.submission import read_metadata_file
from ofmpnet.task import TaskConfig

RUN_CONFIGS = [name for name in configs.names() if configs.kind(configs.find(name)) == configs.RUN]


def test_every_builtin_name_is_a_file_of_the_package_and_every_spelling_finds_it():
    assert {"challenge", "small/ofmpnet_swin_t", "womd/ofmpnet_swin_t", "womd/as_written/ofmpnet_lstm"} <= set(
        configs.names())
    for name in configs.names():
        path = configs.find(name)
        assert path == configs.ROOT / f"{name}.yaml" and path.is_file()
        assert configs.find(f"configs/{name}.yaml") == configs.find(f"{name}.yaml") == path


def test_a_path_wins_over_a_builtin_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "womd").mkdir()
    (tmp_path / "womd" / "ofmpnet_swin_t.yaml").write_text("name: mine\n")
    assert configs.find("womd/ofmpnet_swin_t.yaml") == Path("womd/ofmpnet_swin_t.yaml")
    assert load_run_config("womd/ofmpnet_swin_t.yaml").name == "mine"
    assert load_run_config("womd/ofmpnet_swin_t").name == "womd_ofmpnet_swin_t"  # no such file: the name


def test_an_unknown_name_lists_the_close_ones():
    with pytest.raises(ConfigError) as caught:
        load_run_config("womd/ofmpnet_swin")
    message = str(caught.value)
    assert message.startswith("config 'womd/ofmpnet_swin' is no file and no built-in config; did you mean ")
    assert "womd/ofmpnet_swin_t," in message and "`ofmpnet configs` lists the built-in ones" in message
    with pytest.raises(ConfigError, match="did you mean small/ofmpnet_swin_t"):
        load_run_config("smal/ofmpnet_swin_t")
    with pytest.raises(ConfigError, match="task config 'challange' is no file .* did you mean challenge"):
        TaskConfig.load("challange")


def test_a_users_config_extends_a_builtin_name_unless_a_file_beside_it_has_that_name(tmp_path: Path):
    mine = tmp_path / "mine.yaml"
    mine.write_text("extends: womd/as_written/ofmpnet_lstm\nname: mine\ndata:\n  batch_size: 6\n")
    run, builtin = load_run_config(mine), load_run_config("womd/as_written/ofmpnet_lstm")
    assert (run.name, run.data.batch_size) == ("mine", 6)
    assert (run.model, run.loss, run.optimizer) == (builtin.model, builtin.loss, builtin.optimizer)
    (tmp_path / "womd" / "as_written").mkdir(parents=True)
    (tmp_path / "womd" / "as_written" / "ofmpnet_lstm").write_text("model:\n  name: ofmpnet_unext\n")
    assert load_run_config(mine).model.name == "ofmpnet_unext"
    mine.write_text("extends: womd/ofmpnet_nope\n")
    with pytest.raises(ConfigError, match=r"mine.yaml extends 'womd/ofmpnet_nope': no such file beside it and no "
                                          r"built-in config; did you mean womd/ofmpnet_"):
        load_run_config(mine)


def test_the_tasks_and_the_metadata_by_name():
    assert TaskConfig.load("challenge") == TaskConfig()
    assert TaskConfig.load("small_grid") == feature_config_for("small").task
    metadata = read_metadata_file("submission.example")
    assert metadata["account_name"] == "me@example.com" and metadata["uses_lidar_data"] is False


def test_configs_lists_every_builtin_once_with_its_model_and_preset(capsys: pytest.CaptureFixture[str]):
    assert main(["configs"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == configs.names()
    listed = dict((line.split()[0], line) for line in lines)
    assert "ofmpnet_lstm (paper)" in listed["womd/as_written/ofmpnet_lstm"]
    assert "ofmpnet_swin_t (small)" in listed["small/ofmpnet_swin_t"]
    assert "task config" in listed["challenge"] and all(len(line) <= 132 for line in lines)


@pytest.mark.parametrize("name", RUN_CONFIGS)
def test_configs_show_prints_a_run_config_that_loads_to_the_same_run(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    assert main(["configs", "show", name]) == 0
    shown = tmp_path / "shown.yaml"
    shown.write_text(capsys.readouterr().out)
    assert "extends" not in yaml.safe_load(shown.read_text())
    assert load_run_config(shown) == load_run_config(name)


def test_configs_show_prints_the_task_and_the_metadata(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["configs", "show", "challenge"]) == 0
    shown = tmp_path / "task.yaml"
    shown.write_text(capsys.readouterr().out)
    assert TaskConfig.load(shown) == TaskConfig()
    assert main(["configs", "show", "submission.example"]) == 0
    assert capsys.readouterr().out == (configs.ROOT / "submission.example.yaml").read_text()
    assert main(["configs", "show", "nope"]) == 2
    assert "config 'nope' is no file and no built-in config" in capsys.readouterr().err


def test_the_demo_reads_its_config_before_it_simulates(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "demo"
    assert main(["demo", "--config", "small/ofmpnet_swin", "--out", str(out)]) == 2
    assert "did you mean small/ofmpnet_swin_t" in capsys.readouterr().err
    assert not out.exists()
    broken = tmp_path / "broken.yaml"
    broken.write_text("extends: small/ofmpnet_swin_t\ndata:\n  batch_size: 0\n")
    assert main(["demo", "--config", os.fspath(broken), "--out", str(out)]) == 2
    assert "data.batch_size" in capsys.readouterr().err and not out.exists()
