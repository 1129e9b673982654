"""An ordered registry of named entries (metrics, loss terms): the built-in ones, then those registered, each
under its `key`. It is where an extension joins in one line, and what tables and loops iterate."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import Generic, Protocol, TypeVar, overload

from ofmpnet.errors import OfmpnetError


class Keyed(Protocol):
    @property
    def key(self) -> str: ...


T = TypeVar("T", bound=Keyed)


class Registry(Sequence[T], Generic[T]):
    """The built-in entries, then the registered ones, in order; indexed by position or by key. `kind` names
    an entry in errors ("metric"), which are `error`s; `reserved`, keys that no entry may take (the other keys
    beside the entries' where their values end up)."""

    def __init__(self, builtin: Iterable[T], kind: str, error: type[OfmpnetError] = OfmpnetError,
                 reserved: Iterable[str] = ()) -> None:
        self._entries = {entry.key: entry for entry in builtin}
        self._builtin = frozenset(self._entries)
        self._reserved = frozenset(reserved)
        self._kind, self._error = kind, error

    def register(self, entry: T) -> T:
        """Adds `entry` after the others; its key must be new, and not a reserved one."""
        if entry.key in self._entries:
            raise self._error(f"a {self._kind} named {entry.key!r} is registered already")
        if entry.key in self._reserved:
            raise self._error(f"{entry.key!r} is a reserved name, not one a {self._kind} may take")
        self._entries[entry.key] = entry
        return entry

    def unregister(self, key: str) -> None:
        """Removes a registered entry (the built-in ones stay)."""
        if key in self._builtin or key not in self._entries:
            raise self._error(f"{key!r} is not a registered {self._kind} of one's own")
        del self._entries[key]

    def keys(self) -> tuple[str, ...]:
        return tuple(self._entries)

    @overload
    def __getitem__(self, index: int) -> T: ...
    @overload
    def __getitem__(self, index: slice) -> Sequence[T]: ...
    @overload
    def __getitem__(self, index: str) -> T: ...

    def __getitem__(self, index: int | slice | str) -> T | Sequence[T]:
        if isinstance(index, str):
            if index not in self._entries:
                raise self._error(f"no {self._kind} {index!r}: known are {', '.join(self._entries)}")
            return self._entries[index]
        return tuple(self._entries.values())[index]

    def __contains__(self, item: object) -> bool:
        return item in self._entries or item in self._entries.values()

    def __iter__(self) -> Iterator[T]:
        return iter(tuple(self._entries.values()))

    def __len__(self) -> int:
        return len(self._entries)
