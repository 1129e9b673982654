"""The wheel works installed, outside a clone: tools/wheel_check.py builds the sdist and the wheel, checks them
with twine, installs the wheel into a fresh venv and runs the toolkit from an empty folder (`--version`,
`configs`, `simulate`, `train` for 2 steps, `evaluate` of that checkpoint, `demo --help`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ofmpnet import configs

TOOL = Path(__file__).resolve().parents[1] / "tools" / "wheel_check.py"


def test_the_wheel_installed_in_a_fresh_venv_runs_from_an_empty_folder(tmp_path: Path):
    result = subprocess.run([sys.executable, str(TOOL), "--keep", str(tmp_path)], capture_output=True, text=True,
                            timeout=600)
    report = json.loads(result.stdout)
    failed = [step for step in report["steps"] if step["status"]]
    assert result.returncode == 0 and report["ok"], failed or report
    assert Path(report["imported_from"]).is_relative_to(tmp_path / "venv")
    commands = [step["command"].split()[:2] for step in report["steps"] if step["command"].startswith("ofmpnet")]
    assert [words[1] for words in commands] == ["--version", "configs", "configs", "simulate", "train", "evaluate",
                                                "demo"]
    wheel = report["wheel"]
    assert wheel["missing"] == []
    assert {f"ofmpnet/configs/{name}.yaml" for name in configs.names()} <= set(wheel["configs"])
    assert (tmp_path / "user" / "runs" / "smoke" / "checkpoints" / "last.ckpt").is_file()
