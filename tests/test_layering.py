"""The data flows one way: records -> Scene -> grids and features -> samples -> models -> losses and
metrics -> applications -> commands. A lower layer never loads a higher one."""

from __future__ import annotations

import subprocess
import sys

import pytest

# Each layer and the package modules it must not load (directly or through anything it imports).
ABOVE = {
    "ofmpnet.data": ["ofmpnet.grids", "ofmpnet.features", "ofmpnet.samples", "ofmpnet.losses", "ofmpnet.metrics",
                     "ofmpnet.models", "ofmpnet.inference", "ofmpnet.train"],
    "ofmpnet.samples": ["ofmpnet.models", "ofmpnet.losses", "ofmpnet.metrics", "ofmpnet.inference", "ofmpnet.train"],
    "ofmpnet.models": ["ofmpnet.samples", "ofmpnet.losses", "ofmpnet.metrics", "ofmpnet.inference", "ofmpnet.train"],
    "ofmpnet.metrics": ["ofmpnet.models", "ofmpnet.losses", "ofmpnet.inference", "ofmpnet.train"],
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
