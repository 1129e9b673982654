"""The data flows one way: records -> Scene -> grids and features -> samples -> models -> losses and
metrics -> applications -> commands. A lower layer never loads a higher one."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import ofmpnet

# The layers in the order of `src/ofmpnet/__init__.py`'s map: a module imports only from its own layer and
# the ones before it.
LAYERS = (
    ("errors", "configs", "distributed", "timing", "task", "atomic", "signals", "reference_math", "registry", "protos",
     "checkpoint"),
    ("data",), ("grids",), ("extrapolation", "sim"), ("model_inputs", "features"), ("samples",), ("models",),
    ("losses", "metrics"), ("inference", "export"), ("evaluate", "submission", "viz"), ("run_config", "training"),
    ("commands", "cli"),
)

# Each layer and the package modules it must not load (directly or through anything it imports).
ABOVE = {
    "ofmpnet.data": ["ofmpnet.grids", "ofmpnet.features", "ofmpnet.samples", "ofmpnet.losses", "ofmpnet.metrics",
                     "ofmpnet.models", "ofmpnet.inference", "ofmpnet.training"],
    "ofmpnet.samples": ["ofmpnet.models", "ofmpnet.losses", "ofmpnet.metrics", "ofmpnet.inference", "ofmpnet.training"],
    "ofmpnet.models": ["ofmpnet.grids", "ofmpnet.extrapolation", "ofmpnet.features", "ofmpnet.samples",
                       "ofmpnet.losses", "ofmpnet.metrics", "ofmpnet.inference", "ofmpnet.training"],
    "ofmpnet.metrics": ["ofmpnet.models", "ofmpnet.losses", "ofmpnet.inference", "ofmpnet.training"],
}


def _loaded_after_import(module: str) -> set[str]:
    """The ofmpnet modules a fresh interpreter holds after `import module`."""
    code = f"import sys, {module}; print(' '.join(m for m in sys.modules if m.startswith('ofmpnet')))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(result.stdout.split())


@pytest.mark.parametrize("layer", sorted(ABOVE))
def test_a_layer_loads_nothing_above_it(layer: str):
    loaded = _loaded_after_import(layer)
    assert layer in loaded  # the probe works
    above = sorted(name for name in loaded if any(name == top or name.startswith(top + ".") for top in ABOVE[layer]))
    assert not above, f"importing {layer} loads {above}"


def _package_imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level ofmpnet module) of every ofmpnet import in a source file, lazy ones included."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ofmpnet"):
            modules = [f"ofmpnet.{alias.name}" for alias in node.names] if node.module == "ofmpnet" else [node.module]
        elif isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        else:
            continue
        found += [(node.lineno, module.split(".")[1]) for module in modules
                  if module.startswith("ofmpnet.") and len(module.split(".")) > 1]
    return found


def test_every_module_imports_only_its_layer_and_the_ones_before():
    rank = {name: index for index, layer in enumerate(LAYERS) for name in layer}
    package = Path(ofmpnet.__file__).parent
    backwards = []
    for path in sorted(package.rglob("*.py")):
        module = path.relative_to(package).with_suffix("").parts[0]
        if module == "__init__" or module == "protos":
            continue
        assert module in rank, f"{module} is in no layer: add it to LAYERS and to src/ofmpnet/__init__.py's map"
        backwards += [f"{path.relative_to(package)}:{line} imports ofmpnet.{target}"
                      for line, target in _package_imports(path) if rank.get(target, -1) > rank[module]]
    assert not backwards, "imports against the data flow: " + "; ".join(backwards)
