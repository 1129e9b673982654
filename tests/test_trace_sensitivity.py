"""tools/trace_sensitivity.py on a small batch: smoothing the trace's cross-entropy spreads its flow gradient
over more cells and makes it less sensitive to small moves of the flow."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_smoothing_tames_the_trace_gradient():
    result = subprocess.run([sys.executable, "tools/trace_sensitivity.py", "--scenes", "4", "--smoothing", "0,0.01",
                             "--json"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads(result.stdout)
    plain, smoothed = rows["0"], rows["0.01"]
    assert plain["top10_share"] > 0.5 > smoothed["top10_share"]  # a handful of cells carry the plain gradient
    assert plain["largest"] > 5 * smoothed["largest"]
    for noise in ("1e-05", "0.0001"):
        assert plain[f"change_at_{noise}"] > 5 * smoothed[f"change_at_{noise}"], noise
