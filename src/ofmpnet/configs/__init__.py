"""The built-in configs: the YAML files of this folder, which every command finds by name as well as by path.

    ofmpnet train --config womd/ofmpnet_swin_t     # womd/ofmpnet_swin_t.yaml here
    ofmpnet grids --task challenge ...             # challenge.yaml here
    ofmpnet configs                                # lists them; `ofmpnet configs show NAME` prints one

A reference is a path where a file of that name exists (a path wins), else a built-in name: a file's path
under this folder, without `.yaml`. A leading `configs/` and the `.yaml` may be given too, so the
`configs/womd/ofmpnet_swin_t.yaml` of earlier READMEs still names the same file. An unknown reference is a
`ConfigError` that lists the close matches. `extends:` in a run config follows the same rule (relative to the
file that says it, then a built-in name), so a user's own YAML can say `extends: womd/ofmpnet_swin_t`.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path

import yaml

from ofmpnet.errors import ConfigError

ROOT = Path(__file__).resolve().parent
SUFFIX = ".yaml"
_PREFIX = "configs/"


def names() -> list[str]:
    """Every built-in config's name (its path under this folder without `.yaml`), sorted."""
    return sorted(path.relative_to(ROOT).with_suffix("").as_posix() for path in ROOT.rglob(f"*{SUFFIX}"))


def _key(reference: str) -> str:
    """`reference` as a built-in name would be spelt: `/` separators, no leading `./` or `configs/`, no `.yaml`."""
    return reference.replace(os.sep, "/").removeprefix("./").removeprefix(_PREFIX).removesuffix(SUFFIX)


def builtin(name: str) -> Path | None:
    """The file of built-in config `name` (`womd/ofmpnet_swin_t`, with or without `configs/` and `.yaml`),
    or None."""
    key = _key(name)
    return ROOT / f"{key}{SUFFIX}" if key in names() else None


def find(reference: str | os.PathLike, what: str = "config") -> Path:
    """The file `reference` means: the path where it is a file, else the built-in config of that name.
    Neither is a `ConfigError` naming `what` and the built-in names closest to it."""
    path = Path(reference)
    if path.is_file():
        return path
    if (found := builtin(str(reference))) is not None:
        return found
    problem = "is a folder" if path.is_dir() else "is no file"
    raise ConfigError(f"{what} {str(reference)!r} {problem} and no built-in config{_suggestions(str(reference))}")


def _suggestions(reference: str) -> str:
    """'; did you mean a, b?' for the built-in names nearest `reference` (all of it, then its last part), and
    where to see them all."""
    key = _key(reference)
    known = names()
    by_stem: dict[str, list[str]] = {}
    for name in known:
        by_stem.setdefault(name.rsplit("/", 1)[-1], []).append(name)
    near = difflib.get_close_matches(key, known, n=5, cutoff=0.6)
    for stem in difflib.get_close_matches(key.rsplit("/", 1)[-1], list(by_stem), n=3, cutoff=0.6):
        near += [name for name in by_stem[stem] if name not in near]
    listed = f"; did you mean {', '.join(near[:6])}?" if near else ""
    return f"{listed} (`ofmpnet configs` lists the built-in ones)"


def resolve_base(base: str, referrer: Path) -> Path:
    """The file that `extends: base` in `referrer` means: `base` relative to `referrer`'s folder where that is
    a file, else the built-in config `base`; neither is a `ConfigError` naming the referrer."""
    beside = referrer.parent / base
    if beside.is_file():
        return beside
    if (found := builtin(base)) is not None:
        return found
    raise ConfigError(f"{referrer} extends {base!r}: no such file beside it and no built-in config"
                      f"{_suggestions(base)}")


def summary(name: str) -> str:
    """The first line of built-in config `name`'s leading comment, without the `#`."""
    for line in (ROOT / f"{name}{SUFFIX}").read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("#").strip()
        if line.strip():
            break
    return ""


RUN, TASK, METADATA = "run config", "task config", "submission metadata"


def kind(path: str | os.PathLike) -> str:
    """What a config file holds, by its content: a task config (its one top-level key is `task`), submission
    metadata (it names an `account_name`), else a run config."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise ConfigError(f"cannot read config {path}: {error}") from error
    if isinstance(data, dict) and list(data) == ["task"]:
        return TASK
    return METADATA if isinstance(data, dict) and "account_name" in data else RUN
