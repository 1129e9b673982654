"""Checks `ofmpnet.data.stdsort` against g++'s libstdc++ on random inputs full of ties.

Run with the project's venv (needs g++): .venv/bin/python tools/parity/stdsort_parity.py
It compares, element for element, the order std::sort leaves (with the converter's context-agent
comparison: valid first, then nearer, then more valid states) and the order std::partial_sort(b, e, e)
leaves (the heapsort that introsort falls back to), for a few thousand inputs of 0 to 400 elements.
"""

from __future__ import annotations

import random
import subprocess
import sys
import tempfile
from pathlib import Path

from ofmpnet.data.stdsort import _heap_sort, std_sort

CPP = r"""
#include <algorithm>
#include <cstdio>
#include <vector>
struct Agent { int valid; double dist; int count; };
int main() {
  int cases; if (std::scanf("%d", &cases) != 1) return 1;
  for (int c = 0; c < cases; ++c) {
    int mode, n; std::scanf("%d %d", &mode, &n);
    std::vector<Agent> agents(n); std::vector<int> order(n);
    for (int i = 0; i < n; ++i) {
      std::scanf("%d %lf %d", &agents[i].valid, &agents[i].dist, &agents[i].count);
      order[i] = i;
    }
    auto less = [&](int a, int b) {
      const Agent& x = agents[a]; const Agent& y = agents[b];
      if (x.valid || y.valid) { if (x.valid && y.valid) return x.dist < y.dist; return x.valid ? true : false; }
      return x.count > y.count;
    };
    if (mode == 0) std::sort(order.begin(), order.end(), less);
    else std::partial_sort(order.begin(), order.end(), order.end(), less);
    for (int i = 0; i < n; ++i) std::printf("%d ", order[i]);
    std::printf("\n");
  }
}
"""


def _converter_less(agents: list[tuple[int, float, int]]):
    """The converter's context-agent comparison over indices into `agents` (valid, distance, valid count)."""

    def less(a: int, b: int) -> bool:
        (va, da, ca), (vb, db, cb) = agents[a], agents[b]
        if va or vb:
            return da < db if va and vb else bool(va)
        return ca > cb

    return less


def main() -> int:
    rng = random.Random(0)
    cases = []
    for _ in range(3000):
        n = rng.choice([rng.randrange(0, 20), rng.randrange(0, 130), rng.randrange(100, 400)])
        distances = [rng.choice([0.5, 1.0, 2.0, 3.5]) if rng.random() < 0.5 else rng.random() * 10 for _ in range(n)]
        cases.append((rng.randrange(2), [(rng.randrange(2), distances[i], rng.randrange(0, 6)) for i in range(n)]))
    with tempfile.TemporaryDirectory() as scratch:
        binary = Path(scratch) / "stdsort"
        (Path(scratch) / "stdsort.cc").write_text(CPP)
        subprocess.run(["g++", "-O2", "-o", str(binary), str(Path(scratch) / "stdsort.cc")], check=True)
        lines = [str(len(cases))]
        for mode, agents in cases:
            lines.append(f"{mode} {len(agents)}")
            lines.extend(f"{v} {d!r} {c}" for v, d, c in agents)
        run = subprocess.run([str(binary)], input="\n".join(lines), capture_output=True, text=True, check=True)
    outputs = run.stdout.splitlines()
    failures = 0
    for (mode, agents), line in zip(cases, outputs, strict=True):
        less = _converter_less(agents)
        if mode == 0:
            ours = std_sort(range(len(agents)), less)
        else:
            ours = list(range(len(agents)))
            _heap_sort(ours, 0, len(ours), less)
        theirs = [int(token) for token in line.split()]
        failures += ours != theirs
    print(f"{len(cases) - failures}/{len(cases)} orders identical to libstdc++ (std::sort and std::partial_sort)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
