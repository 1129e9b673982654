"""`ofmpnet configs`: the built-in configs (`ofmpnet.configs`), one line each, or one of them resolved.

    ofmpnet configs                              # name, model and preset (or kind), what it is
    ofmpnet configs show womd/ofmpnet_swin_t     # the whole run config after `extends`, as YAML

What `show` prints is a complete config: saved to a file, it loads to the same run (or task) as the name.
"""

from __future__ import annotations

import argparse
import dataclasses

import yaml

from ofmpnet import configs
from ofmpnet.run_config import load_run_config
from ofmpnet.task import TaskConfig

HELP = "list the built-in configs, or print one resolved (`configs show NAME`)"

_LINE = 132  # a listing line's most characters


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="show NAME")
    show = actions.add_parser("show", help="print a built-in config resolved (after `extends`), ready to edit",
                              description="Print a built-in config resolved (after `extends`), ready to edit.")
    show.add_argument("name", help="a built-in name, as `ofmpnet configs` lists them (or a config's path)")


def run(args: argparse.Namespace) -> int:
    if args.action == "show":
        print(resolved_text(args.name), end="")
        return 0
    rows = [_row(name) for name in configs.names()]
    width = max(len(row[0]) for row in rows)
    for name, what, text in rows:
        line = f"{name:<{width}}  {what:<28}  {text}".rstrip()
        print(line if len(line) <= _LINE else line[: _LINE - 3] + "...")
    return 0


def resolved_text(reference: str) -> str:
    """Built-in config (or config file) `reference` as one self-contained YAML text: a run config with every
    field (after `extends` and the defaults), a task config with every field, submission metadata as it is."""
    path = configs.find(reference)
    resolved = path.resolve()
    inside = resolved.is_relative_to(configs.ROOT)
    name = resolved.relative_to(configs.ROOT).with_suffix("").as_posix() if inside else None
    kind = configs.kind(path)
    if kind == configs.METADATA:
        return path.read_text()
    header = f"# {name or path} as `ofmpnet configs show` resolves it: `extends` followed, every default filled in"
    if kind == configs.TASK:
        body = {"task": dataclasses.asdict(TaskConfig.load(path))}
    else:
        body = load_run_config(path).to_dict()
    return f"{header}\n{yaml.safe_dump(body, sort_keys=False)}"


def _row(name: str) -> tuple[str, str, str]:
    """(name, what it is: its model and preset or its kind, the first line of its comment) of a built-in
    config."""
    kind = configs.kind(configs.find(name))
    if kind == configs.RUN:
        run_config = load_run_config(name)
        kind = f"{run_config.model.name} ({run_config.model.preset})"
    return name, kind, configs.summary(name)
