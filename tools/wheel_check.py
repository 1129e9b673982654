"""Does the toolkit work installed from its wheel, outside a clone? Builds the sdist and the wheel, checks their
metadata with twine, installs the wheel (not editable) into a fresh venv, and runs the toolkit as a new user
would from an empty folder outside the clone: JSON out, one entry per command with its exit status and
seconds, then the wheel's size and its config files.

    .venv/bin/python tools/wheel_check.py [--keep DIR]

The fresh venv has no pip and downloads nothing: this venv's pip installs the wheel into it with `--no-deps`,
and a `.pth` file lends it the dependencies installed here (torch included). The check fails (exit status 1)
where a command fails, where `ofmpnet` is imported from anywhere but the fresh venv, or where the wheel lacks a
built-in config or `py.typed`. tests/test_wheel.py runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "src" / "ofmpnet" / "configs"

# What a new user types after `pip install ofmpnet`, in an empty folder: each is run there, in order.
SMOKE = (
    ("ofmpnet", "--version"),
    ("ofmpnet", "configs"),
    ("ofmpnet", "configs", "show", "small/ofmpnet_swin_t"),
    ("ofmpnet", "simulate", "--out", "data", "--scenes", "4", "--quiet"),
    ("ofmpnet", "train", "--config", "small/ofmpnet_swin_t", "--max-steps", "2", "data.root=data",
     "data.batch_size=2", "data.num_workers=0", "trainer.num_images=0", "trainer.progress_bar=false",
     "out_dir=runs", "name=smoke"),
    ("ofmpnet", "evaluate", "--checkpoint", "runs/smoke/checkpoints/last.ckpt", "--model", "cv",
     "--data", "data/tf_example/validation/*", "--quiet"),
    ("ofmpnet", "demo", "--help"),
)


def run(command: list[str], cwd: Path, env: dict[str, str]) -> dict:
    """Runs `command`; its exit status, seconds and (on failure) its output's tail."""
    started = time.monotonic()
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    entry = {"command": " ".join(command), "status": result.returncode,
             "seconds": round(time.monotonic() - started, 1)}
    if result.returncode:
        entry["output"] = (result.stdout + result.stderr)[-3000:]
    return entry


def build(out: Path, env: dict[str, str]) -> list[dict]:
    """sdist and wheel into `out` (no isolation: this venv's setuptools, nothing downloaded), then twine check."""
    steps = [run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(REPO)], REPO, env)]
    if steps[-1]["status"] == 0:
        twine = Path(sys.executable).with_name("twine")
        steps.append(run([str(twine), "check", "--strict", *map(str, sorted(out.iterdir()))], REPO, env))
    return steps


def fresh_venv(folder: Path, wheel: Path, env: dict[str, str]) -> tuple[Path, dict]:
    """A venv without pip, the wheel installed into it (not editable), and this venv's site-packages lent to it
    for the dependencies. Returns its bin folder and the install step."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(folder)], check=True)
    python = folder / "bin" / "python"
    step = run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                "--quiet", str(wheel)], folder, env)
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    (Path(purelib) / "_lent_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return folder / "bin", step


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", type=Path, help="work in DIR and keep it (default: a temporary folder)")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="ofmpnet-wheel-"))
    work.mkdir(parents=True, exist_ok=True)
    env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}
    shutil.rmtree(work / "dist", ignore_errors=True)  # a kept folder's earlier wheel is not this one
    report: dict = {"steps": build(work / "dist", env)}
    ok = all(step["status"] == 0 for step in report["steps"])
    if ok:
        wheel = next((work / "dist").glob("*.whl"))
        names = zipfile.ZipFile(wheel).namelist()
        expected = {f"ofmpnet/configs/{path.relative_to(CONFIGS).as_posix()}" for path in CONFIGS.rglob("*.yaml")}
        report["wheel"] = {"file": wheel.name, "kilobytes": round(wheel.stat().st_size / 1024),
                           "configs": sorted(name for name in names if name.startswith("ofmpnet/configs/")),
                           "missing": sorted(expected - set(names)) + ([] if "ofmpnet/py.typed" in names
                                                                       else ["ofmpnet/py.typed"])}
        ok = not report["wheel"]["missing"]
        bin_folder, install = fresh_venv(work / "venv", wheel, env)
        report["steps"].append(install)
        ok = ok and install["status"] == 0
        home = work / "user"  # an empty folder outside the clone
        home.mkdir(exist_ok=True)
        env = {**env, "PATH": f"{bin_folder}{os.pathsep}{env.get('PATH', '')}", "VIRTUAL_ENV": str(work / "venv")}
        imported = subprocess.run([str(bin_folder / "python"), "-c", "import ofmpnet; print(ofmpnet.__file__)"],
                                  cwd=home, env=env, capture_output=True, text=True)
        report["imported_from"] = imported.stdout.strip() or imported.stderr[-1000:]
        ok = ok and imported.returncode == 0 and Path(report["imported_from"]).is_relative_to(work / "venv")
        for command in SMOKE if ok else ():
            report["steps"].append(run(list(command), home, env))
            if report["steps"][-1]["status"]:
                break
        ok = ok and all(step["status"] == 0 for step in report["steps"])
    report["ok"] = ok
    print(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
