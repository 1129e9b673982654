"""What the fuzz tests share: damaged bytes, and the tally of how their cases ended (conftest's
`fuzz_outcomes` fixture). Importable from the tests because pyproject.toml puts tests/ on pytest's path."""

from __future__ import annotations

import collections

from hypothesis import strategies as st


class FuzzOutcomes:
    """How the cases of a fuzz module's tests ended (`count("bytes", "built")`), printed when the module ends
    (`pytest -s` shows it) for the record; any other ending fails its test, so failures are always 0."""

    def __init__(self) -> None:
        self.counts: dict[str, collections.Counter[str]] = {}

    def count(self, test: str, outcome: str) -> None:
        self.counts.setdefault(test, collections.Counter())[outcome] += 1

    def __getitem__(self, test: str) -> collections.Counter[str]:
        return self.counts[test]


def byte_flips(payload: bytes, most: int = 4) -> st.SearchStrategy[bytes]:
    """`payload` with 1 to `most` of its bytes XORed with a non-zero mask."""
    changes = st.lists(st.tuples(st.integers(0, len(payload) - 1), st.integers(1, 255)), min_size=1, max_size=most)

    def flip(positions_and_masks: list[tuple[int, int]]) -> bytes:
        damaged = bytearray(payload)
        for position, mask in positions_and_masks:
            damaged[position] ^= mask
        return bytes(damaged)

    return changes.map(flip)
