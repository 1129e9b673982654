"""`std_sort`: the element order of libstdc++'s `std::sort` (GCC's introsort), ties included.

Waymo's scenario converter orders context agents with `std::sort`, which is not stable: agents that
compare equal (e.g. two agents invalid at the current step with as many valid states) end up in an
order that only the algorithm itself defines. To put every agent in the slot the converter gives it, we
replay the algorithm step by step: introsort with median-of-three pivots down to runs of 16, heapsort
where the recursion gets too deep, then a final insertion sort. Checked against g++'s `std::sort` by
tools/parity/stdsort_parity.py.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

T = TypeVar("T")
Less = Callable[[T, T], bool]

_THRESHOLD = 16  # libstdc++'s _S_threshold


def std_sort(items: Sequence[T], less: Less) -> list[T]:
    """A copy of `items` in the order `std::sort(begin, end, less)` leaves them; `less` must be a strict
    weak ordering, as std::sort requires."""
    values = list(items)
    if len(values) > 1:
        _introsort_loop(values, 0, len(values), 2 * (len(values).bit_length() - 1), less)
        _final_insertion_sort(values, 0, len(values), less)
    return values


def _introsort_loop(a: list, first: int, last: int, depth_limit: int, less: Less) -> None:
    while last - first > _THRESHOLD:
        if depth_limit == 0:
            _heap_sort(a, first, last, less)
            return
        depth_limit -= 1
        cut = _partition_pivot(a, first, last, less)
        _introsort_loop(a, cut, last, depth_limit, less)
        last = cut


def _partition_pivot(a: list, first: int, last: int, less: Less) -> int:
    mid = first + (last - first) // 2
    _move_median_to_first(a, first, first + 1, mid, last - 1, less)
    return _unguarded_partition(a, first + 1, last, first, less)


def _move_median_to_first(a: list, result: int, i: int, j: int, k: int, less: Less) -> None:
    if less(a[i], a[j]):
        if less(a[j], a[k]):
            median = j
        elif less(a[i], a[k]):
            median = k
        else:
            median = i
    elif less(a[i], a[k]):
        median = i
    elif less(a[j], a[k]):
        median = k
    else:
        median = j
    a[result], a[median] = a[median], a[result]


def _unguarded_partition(a: list, first: int, last: int, pivot: int, less: Less) -> int:
    while True:
        while less(a[first], a[pivot]):
            first += 1
        last -= 1
        while less(a[pivot], a[last]):
            last -= 1
        if not first < last:
            return first
        a[first], a[last] = a[last], a[first]
        first += 1


def _final_insertion_sort(a: list, first: int, last: int, less: Less) -> None:
    if last - first > _THRESHOLD:
        _insertion_sort(a, first, first + _THRESHOLD, less)
        for i in range(first + _THRESHOLD, last):
            _unguarded_linear_insert(a, i, less)
    else:
        _insertion_sort(a, first, last, less)


def _insertion_sort(a: list, first: int, last: int, less: Less) -> None:
    for i in range(first + 1, last):
        if less(a[i], a[first]):
            a[first : i + 1] = [a[i]] + a[first:i]
        else:
            _unguarded_linear_insert(a, i, less)


def _unguarded_linear_insert(a: list, last: int, less: Less) -> None:
    value = a[last]
    while less(value, a[last - 1]):
        a[last] = a[last - 1]
        last -= 1
    a[last] = value


def _heap_sort(a: list, first: int, last: int, less: Less) -> None:
    """std::partial_sort(first, last, last): make_heap, then pop the maximum to the back, repeatedly."""
    length = last - first
    if length >= 2:
        parent = (length - 2) // 2
        while True:
            _adjust_heap(a, first, parent, length, a[first + parent], less)
            if parent == 0:
                break
            parent -= 1
    while last - first > 1:
        last -= 1
        value = a[last]
        a[last] = a[first]
        _adjust_heap(a, first, 0, last - first, value, less)


def _adjust_heap(a: list, first: int, hole: int, length: int, value: T, less: Less) -> None:
    top = hole
    child = hole
    while child < (length - 1) // 2:
        child = 2 * (child + 1)
        if less(a[first + child], a[first + child - 1]):
            child -= 1
        a[first + hole] = a[first + child]
        hole = child
    if length % 2 == 0 and child == (length - 2) // 2:
        child = 2 * (child + 1)
        a[first + hole] = a[first + child - 1]
        hole = child - 1
    parent = (hole - 1) // 2
    while hole > top and less(a[first + parent], value):
        a[first + hole] = a[first + parent]
        hole = parent
        parent = (hole - 1) // 2
    a[first + hole] = value
