"""A read-through cache of the items last used: a city's tiles, atlases and shares do not all fit in memory."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any


class Recent:
    """The ``keep`` items last asked for, each made by ``make(key)`` when it is not held."""

    def __init__(self, make: Callable[[Hashable], Any], keep: int):
        self.make, self.keep = make, keep
        self._items: OrderedDict = OrderedDict()

    def __call__(self, key: Hashable) -> Any:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = self.make(key)
        self.put(key, value)
        return value

    def put(self, key: Hashable, value: Any) -> None:
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.keep:
            self._items.popitem(last=False)

    def pop(self, key: Hashable) -> None:
        self._items.pop(key, None)

    def __len__(self) -> int:
        return len(self._items)
