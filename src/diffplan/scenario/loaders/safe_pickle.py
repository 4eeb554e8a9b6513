"""A restricted unpickler for data-only pickles (ScenarioNet scenario files).

Unpickling is code execution: every global a pickle names is imported and may be called. This
module admits only the globals that rebuild plain numpy arrays and scalars and refuses every other
one *before* it is looked up, so nothing named by a hostile file is ever imported or called.

What the shared nuScenes pickles reference (checked with ``pickletools.genops`` and a recording
``find_class``): ``numpy.core.multiarray._reconstruct``, ``numpy.ndarray`` and ``numpy.dtype``,
nothing else; dicts, lists, tuples, sets, str, bytes, int, float, bool and None come from pickle
opcodes and need no global at protocol 4. Admitted on top of those: the ``numpy._core`` spelling
numpy 2 writes, ``scalar`` (numpy scalars are plain data too), ``numpy._core.numeric._frombuffer``
(how numpy writes arrays at protocol 5, Python 3.14's default) and ``builtins.set``/``frozenset``
(how protocol 3, Python 3.0-3.7's default, writes sets; calling them only iterates plain data). No
other builtin is admitted: protocol 0-2 pickles (``_codecs.encode`` for bytes) and Python
``complex`` values (``builtins.complex``) are refused.

The admitted names are not numpy's own callables but guards:

- ``_reconstruct`` only creates an empty placeholder array; its contents arrive through
  ``__setstate__``, where the dtype is checked and rebuilt from its type string (so a dtype whose
  pickled state forges flags is never used to interpret raw bytes) before numpy sees the data.
- ``_frombuffer`` copies in-band bytes into an array of a checked plain dtype.
- ``numpy.ndarray`` cannot be called directly from a pickle (that would read a raw buffer).
- Only plain dtypes are admitted: bool, integers, floats, complex, fixed-width str/bytes and
  datetimes. Object, structured and sub-array dtypes are refused, even when their elements are plain
  data, so an object array cannot smuggle a pointer interpretation or a hostile element.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import IO, Any

import numpy as np

from diffplan.errors import DataError, UnsafePickleError

_PLAIN_DTYPE_KINDS = frozenset("biufcUSMm")


def _plain_dtype(path: Path, dtype: object) -> np.dtype[Any]:
    """A fresh dtype equal to ``dtype`` if it is a plain (non-object, unstructured) one."""
    if not isinstance(dtype, np.dtype):
        raise UnsafePickleError(path, "dtype", type(dtype).__name__, "array dtype is not a numpy dtype")
    if dtype.kind not in _PLAIN_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise UnsafePickleError(path, "dtype", str(dtype),
                                "only plain numeric, bool, str and bytes dtypes are admitted")
    return np.dtype(dtype.str)


class _GuardedArray(np.ndarray[Any, np.dtype[Any]]):
    """Placeholder class for arrays while a pickle is read; converted to ``np.ndarray`` afterwards."""

    _source: Path = Path("<pickle>")

    def __new__(cls, *args: object, **kwargs: object) -> _GuardedArray:
        raise UnsafePickleError(cls._source, "global", "numpy.ndarray",
                                "calling ndarray directly (raw buffer) is refused")

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise DataError(self._source, "ndarray state", type(state).__name__, "malformed array state")
        head, (shape, dtype, fortran, raw) = state[:-4], state[-4:]
        plain = _plain_dtype(self._source, dtype)
        if not isinstance(raw, bytes | bytearray):
            raise UnsafePickleError(self._source, "ndarray data", type(raw).__name__, "array data is not raw bytes")
        super().__setstate__((*head, shape, plain, fortran, raw))


def _unpickler_class(path: Path) -> type[pickle.Unpickler]:
    guarded = type("_GuardedArrayFor", (_GuardedArray,), {"_source": path})

    def reconstruct(subtype: object, shape: object, typecode: object) -> np.ndarray[Any, np.dtype[Any]]:
        if subtype is not guarded:
            raise UnsafePickleError(path, "global", repr(subtype), "array subtype is not numpy.ndarray")
        return np.ndarray.__new__(guarded, (0,), np.uint8)

    def scalar(dtype: object, data: object = None) -> np.generic:
        plain = _plain_dtype(path, dtype)
        if not isinstance(data, bytes) or len(data) != plain.itemsize:
            raise DataError(path, "scalar", type(data).__name__, f"scalar data is not {plain.itemsize} raw bytes")
        return np.frombuffer(data, dtype=plain)[0]

    def frombuffer(buf: object, dtype: object, shape: object, order: object = "C") -> np.ndarray[Any, np.dtype[Any]]:
        plain = _plain_dtype(path, dtype)
        if not isinstance(buf, bytes | bytearray) or order not in ("C", "F"):
            raise DataError(path, "ndarray data", type(buf).__name__, "array data is not in-band raw bytes")
        if not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise DataError(path, "ndarray shape", shape, "not a tuple of non-negative ints")
        if len(buf) != plain.itemsize * int(np.prod(shape, dtype=np.int64)):
            raise DataError(path, "ndarray data", len(buf), f"byte count does not match shape {shape} of {plain}")
        return np.frombuffer(bytes(buf), dtype=plain).reshape(shape, order=order).copy(order=order)

    allowed: dict[tuple[str, str], object] = {
        ("numpy.core.numeric", "_frombuffer"): frombuffer,
        ("numpy._core.numeric", "_frombuffer"): frombuffer,
        ("numpy.core.multiarray", "_reconstruct"): reconstruct,
        ("numpy._core.multiarray", "_reconstruct"): reconstruct,
        ("numpy.core.multiarray", "scalar"): scalar,
        ("numpy._core.multiarray", "scalar"): scalar,
        ("numpy", "ndarray"): guarded,
        ("numpy", "dtype"): np.dtype,
        ("builtins", "set"): set,  # protocols 2-3 write sets as set(list); pure containers
        ("builtins", "frozenset"): frozenset,
    }

    class Restricted(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            try:
                return allowed[(module, name)]
            except KeyError:
                raise UnsafePickleError(path, "global", f"{module}.{name}", "not plain data; refused") from None

        def persistent_load(self, pid: Any) -> Any:
            raise UnsafePickleError(path, "persistent_id", pid, "persistent references are refused")

    return Restricted


_CONTAINERS = (np.ndarray, np.dtype, dict, list, tuple)


def _to_plain(path: Path, obj: Any) -> Any:
    """Replace guarded arrays by ordinary ones and re-check loose dtypes, through every container."""
    if isinstance(obj, _GuardedArray):
        return obj.view(np.ndarray)
    if isinstance(obj, np.dtype):
        return _plain_dtype(path, obj)
    if isinstance(obj, dict):
        return {_to_plain(path, k): _to_plain(path, v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        if not any(isinstance(v, _CONTAINERS) for v in obj):
            return obj  # the common case (a polyline of float tuples): nothing to convert
        items = [_to_plain(path, v) for v in obj]
        return items if isinstance(obj, list) else tuple(items)
    return obj  # str, bytes, numbers, None, numpy scalars, sets/frozensets (hashable members only)


def safe_load_file(path: Path, file: IO[bytes]) -> object:
    """Unpickle an open binary file with the restricted rules (``path`` names it in errors)."""
    try:
        raw = _unpickler_class(path)(file).load()
        return _to_plain(path, raw)
    except DataError:
        raise
    except RecursionError:
        raise DataError(path, "pickle", None, "nesting too deep") from None
    except (pickle.UnpicklingError, EOFError) as e:
        raise DataError(path, "pickle", None, f"truncated or corrupt pickle: {e}") from None
    except (ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError, OverflowError) as e:
        raise DataError(path, "pickle", None, f"malformed pickle: {type(e).__name__}: {e}") from None


def safe_load(path: Path) -> object:
    """Load a data-only pickle; anything but plain containers, numbers, str and numpy arrays is refused.

    Raises :class:`~diffplan.errors.UnsafePickleError` (field ``"global"``, value ``"module.name"``)
    for a global outside the admitted set, and :class:`~diffplan.errors.DataError` for a missing,
    truncated or malformed file.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return safe_load_file(path, fh)
    except OSError as e:
        raise DataError(path, "file", str(path), f"cannot read: {e.strerror or e}") from None
