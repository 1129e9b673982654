"""Importing `ofmpnet.training` changes no global state: it sets no warnings filter and no signal handler
(`train` silences its own warnings and defers stop signals while it runs, and restores both after)."""

from __future__ import annotations

import json
import subprocess
import sys

# The modules that importing ofmpnet.training loads from outside the package (torch, numpy and Lightning set
# warnings filters of their own as they load), in the order they loaded.
_DEPENDENCIES = ("import json, sys, ofmpnet.training; print(json.dumps([name for name in sys.modules "
                 "if name.split('.')[0] not in ('ofmpnet', '__main__')]))")

# With those loaded first, the process's warnings filters and stop-signal handlers before and after the import.
_PROBE = """
import importlib, json, signal, sys, warnings
for name in json.loads(sys.argv[1]):
    try:
        importlib.import_module(name)
    except Exception:  # an alias or a module that only its package can load: loaded as before, if at all
        pass
def state():
    handlers = [repr(signal.getsignal(signum)) for signum in (signal.SIGINT, signal.SIGTERM)]
    return {"filters": [repr(entry) for entry in warnings.filters], "handlers": handlers}
before = state()
import ofmpnet.training
print(json.dumps({"before": before, "after": state(),
                  "loaded": [name for name in sys.modules if name.startswith("ofmpnet.training")]}))
"""


def _python(*args: str) -> str:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, check=True).stdout


def test_importing_training_sets_no_warnings_filter_and_no_signal_handler():
    dependencies = _python("-c", _DEPENDENCIES)
    result = json.loads(_python("-c", _PROBE, dependencies))
    assert "ofmpnet.training.trainer" in result["loaded"]  # the probe imported the package, not an earlier copy
    assert result["after"]["filters"] == result["before"]["filters"]
    assert result["after"]["handlers"] == result["before"]["handlers"]
