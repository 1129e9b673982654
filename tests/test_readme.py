"""The README's step-by-step commands run as printed, in order, in an empty folder: the block after its
`<!-- walkthrough -->` marker, each command (joined over its `\\` continuations, comments dropped) through
`ofmpnet.cli.main`."""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from ofmpnet.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"


def walkthrough() -> list[list[str]]:
    """The commands of the README's walkthrough block, as argument lists without the leading `ofmpnet`."""
    text = README.read_text()
    block = text[text.index("<!-- walkthrough -->"):]
    start = block.index("```bash\n") + len("```bash\n")
    block = block[start:block.index("\n```", start)]
    commands = []
    for line in block.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        if words:
            assert words[0] == "ofmpnet", line
            commands.append(words[1:])
    return commands


def test_the_walkthrough_holds_the_pipeline():
    assert [words[0] for words in walkthrough()] == ["simulate", "train", "evaluate", "visualize", "predict",
                                                     "submit", "export"]


def test_the_walkthrough_runs_as_printed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]):
    monkeypatch.chdir(tmp_path)
    for words in walkthrough():
        status = main(words)
        captured = capsys.readouterr()
        assert status == 0, (words, captured.err[-2000:])
    assert (tmp_path / "results" / "metrics.json").is_file() and (tmp_path / "viz" / "index.html").is_file()
    assert (tmp_path / "submission.tar.gz").is_file() and (tmp_path / "model.onnx").is_file()
