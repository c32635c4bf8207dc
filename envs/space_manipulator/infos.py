"""Per-env info dicts built from one step's batched arrays, an entry at a time when it is read.

A step of the batched env computes everything as arrays (B envs at once). Building B dicts of
some thirty entries each, every step, cost a sixth of a batch-64 step, most of it for entries
nobody reads (a training loop reads the rewards and a few measurements). :class:`StepInfo` is
the info of one env: a mutable mapping that makes an entry from the step's
:class:`InfoBatch` the first time it is read, and holds it from then on, so that each entry is
what the eager dict held (the same values, the same types: row views of fresh copies, Python
floats and bools). Iterating, ``len``, ``==``, ``copy()``, pickling and ``dict(info)`` see
every entry; a copy or a pickle is a plain ``dict``.
"""

from __future__ import annotations

from collections.abc import MutableMapping
from typing import Any, Callable, Dict, Iterator, List


_NONE_DELETED = frozenset()


class InfoBatch:
    """One step's entries for every env: ``makers[key](i)`` makes env ``i``'s value of ``key``.

    :param num_envs: the batch size B
    :param makers: one function per key, in the order the keys are listed
    """

    __slots__ = ("num_envs", "makers")

    def __init__(self, num_envs: int, makers: Dict[str, Callable[[int], Any]]):
        self.num_envs = num_envs
        self.makers = makers

    def infos(self) -> List["StepInfo"]:
        """The B per-env infos of this step."""
        return [StepInfo(self, i) for i in range(self.num_envs)]


class StepInfo(MutableMapping):
    """The info dict of env ``index`` at one step (see the module docstring).

    :param batch: the step's :class:`InfoBatch`
    :param index: the env's index in it
    """

    __slots__ = ("_batch", "_index", "_data", "_deleted")

    def __init__(self, batch: InfoBatch, index: int):
        self._batch, self._index = batch, index
        self._data: Dict[str, Any] = {}
        self._deleted = _NONE_DELETED  # a set of its own on the first deletion

    def _fill(self) -> Dict[str, Any]:
        """Every entry made (in the keys' order), then the ones set later."""
        data = self._data
        for key, make in self._batch.makers.items():
            if key not in data and key not in self._deleted:
                data[key] = make(self._index)
        order = [k for k in self._batch.makers if k not in self._deleted] + [k for k in data if k not in self._batch.makers]
        self._data = {k: data[k] for k in order}
        return self._data

    def __getitem__(self, key: str) -> Any:
        data = self._data
        if key in data:
            return data[key]
        make = self._batch.makers.get(key)
        if make is None or key in self._deleted:
            raise KeyError(key)
        value = data[key] = make(self._index)
        return value

    def __setitem__(self, key: str, value: Any) -> None:
        self._data[key] = value
        if key in self._deleted:
            self._deleted = self._deleted - {key}

    def __delitem__(self, key: str) -> None:
        if key not in self:
            raise KeyError(key)
        self._data.pop(key, None)
        if key in self._batch.makers:
            self._deleted = self._deleted | {key}

    def __contains__(self, key: object) -> bool:
        return key in self._data or (key in self._batch.makers and key not in self._deleted)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._fill()))

    def __len__(self) -> int:
        return len(self._fill())

    def get(self, key: str, default: Any = None) -> Any:
        return self[key] if key in self else default

    def copy(self) -> Dict[str, Any]:
        """A plain ``dict`` with every entry (as ``dict.copy``: the values themselves, not copies)."""
        return dict(self._fill())

    def __eq__(self, other: object) -> bool:
        if isinstance(other, StepInfo):
            other = other._fill()
        return self._fill() == other

    __hash__ = None  # mutable, as a dict

    def __reduce__(self):  # pickles (and deep-copies) as the plain dict it stands for
        return (dict, (self._fill(),))

    def __repr__(self) -> str:
        return repr(self._fill())
