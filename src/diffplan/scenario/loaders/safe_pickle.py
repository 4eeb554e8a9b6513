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

Real ScenarioNet datasets (the Waymo conversions) add two classes, both read as plain dicts without
importing anything: ``metadrive.scenario.scenario_description.ScenarioDescription`` (ScenarioNet's
dict subclass for the top level, written as ``NEWOBJ`` with no arguments) and
``collections.defaultdict`` (``metadata.number_summary``), whose default factory
(``builtins.int`` in the files; ``float``, ``str``, ``bool``, ``list``, ``dict``, ``tuple`` and
``set`` are admitted too) is admitted only as that argument: as a callable of its own it refuses.

Resource bounds (a pickle of a few hundred bytes must not hang or exhaust memory):

- The file is read into memory (at most ``MAX_FILE_BYTES``) and its opcodes are scanned before
  anything is built: a declared length (bytes, str, long) beyond the end of the file, or a memo
  index larger than the number of opcodes (the C unpickler would allocate and zero a memo table of
  that size), is refused, so every allocation is bounded by the file size.
- Array shapes are checked against the bytes actually present, in Python integers (no overflow).
- The conversion to plain containers is memoised by object identity, so shared references (the
  "billion laughs" list holding the same list ten times, thirty deep) cost one visit each; it also
  counts the elements a consumer walking the result would meet through those references, and
  refuses more than ``MAX_EXPANDED`` (the bomb claims 10^30), self-referencing containers and
  nesting deeper than ``MAX_DEPTH``.

Not bounded: hashing a dict key or set member is done by the unpickler itself, and a tuple key
built from shared tuples hashes every shared reference again (tuples do not cache their hash).
"""

from __future__ import annotations

import io
import pickle
import pickletools
from pathlib import Path
from typing import IO, Any

import numpy as np

from diffplan.errors import DataError, UnsafePickleError

_PLAIN_DTYPE_KINDS = frozenset("biufcUSMm")
MAX_FILE_BYTES = 1 << 30  #: larger pickles are refused (the shared scenarios are at most 5 MB)
MAX_DEPTH = 64  #: container nesting (the real Waymo maps nest 7 deep)
MAX_EXPANDED = 10_000_000  #: elements met walking the result through shared references (real files: < 0.1 M)
_LENGTH_OPS = frozenset({"BINBYTES", "BINBYTES8", "SHORT_BINBYTES", "BYTEARRAY8", "BINUNICODE",
                         "BINUNICODE8", "SHORT_BINUNICODE", "BINSTRING", "SHORT_BINSTRING", "LONG4"})
_PUT_OPS = frozenset({"PUT", "BINPUT", "LONG_BINPUT"})


def _plain_dtype(path: Path, dtype: object) -> np.dtype[Any]:
    """A fresh dtype equal to ``dtype`` if it is a plain (non-object, unstructured) one."""
    if not isinstance(dtype, np.dtype):
        raise UnsafePickleError(path, "dtype", type(dtype).__name__, "array dtype is not a numpy dtype")
    if dtype.kind not in _PLAIN_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise UnsafePickleError(path, "dtype", str(dtype),
                                "only plain numeric, bool, str and bytes dtypes are admitted")
    return np.dtype(dtype.str)


def _checked_shape(path: Path, shape: object, dtype: np.dtype[Any], nbytes: int) -> tuple[int, ...]:
    """``shape`` if it is a tuple of non-negative ints whose array of ``dtype`` holds ``nbytes`` bytes."""
    if isinstance(shape, int):
        shape = (shape,)
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape) or len(shape) > 32:
        raise DataError(path, "ndarray shape", shape, "not a tuple of at most 32 non-negative ints")
    count = 1
    for n in shape:  # Python ints: a claimed 10^12 elements cannot overflow into a match
        count *= n
    if count * dtype.itemsize != nbytes:
        raise DataError(path, "ndarray shape", shape, f"needs {count * dtype.itemsize} bytes of {dtype}, "
                        f"the pickle holds {nbytes}")
    return shape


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
        shape = _checked_shape(self._source, shape, plain, len(raw))
        super().__setstate__((*head, shape, plain, fortran, raw))


class _PlainDict(dict[Any, Any]):
    """Stands in for ScenarioNet's ``ScenarioDescription``: ``NEWOBJ`` on it yields a plain dict."""

    def __new__(cls, *args: object, **kwargs: object) -> Any:
        if args or kwargs:
            raise DataError(cls._source, "ScenarioDescription", len(args) + len(kwargs),
                            "expected no constructor arguments")
        return {}

    _source: Path = Path("<pickle>")


class _Factory:
    """A builtin type admitted only as a ``defaultdict``'s default factory, never called."""

    def __init__(self, path: Path, name: str) -> None:
        self.path, self.name = path, name

    def __call__(self, *args: object) -> object:
        raise UnsafePickleError(self.path, "global", f"builtins.{self.name}",
                                "admitted only as a defaultdict factory; calling it is refused")


_FACTORIES = ("int", "float", "str", "bool", "list", "dict", "tuple")


def _unpickler_class(path: Path) -> type[pickle.Unpickler]:
    guarded = type("_GuardedArrayFor", (_GuardedArray,), {"_source": path})
    plain_dict = type("_PlainDictFor", (_PlainDict,), {"_source": path})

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
        dims = _checked_shape(path, shape, plain, len(buf))
        return np.frombuffer(bytes(buf), dtype=plain).reshape(dims, order=order).copy(order=order)

    def defaultdict(factory: object = None) -> dict[Any, Any]:
        if factory is not None and not isinstance(factory, _Factory) and factory not in (set, frozenset):
            raise UnsafePickleError(path, "global", "collections.defaultdict",
                                    f"default factory {type(factory).__name__} is not a builtin type")
        return {}  # the factory matters only for missing keys; the plain dict has none to fill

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
        ("metadrive.scenario.scenario_description", "ScenarioDescription"): plain_dict,
        ("collections", "defaultdict"): defaultdict,
        **{("builtins", name): _Factory(path, name) for name in _FACTORIES},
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


def _scan(path: Path, data: bytes) -> None:
    """Refuse, before anything is built, opcodes that would make the unpickler allocate beyond the file.

    ``pickletools.genops`` reads each declared length from an in-memory stream, which returns no more
    than the file holds, and fails on a short read; memo indices must stay below the opcode count.
    """
    count = 0
    try:
        for count, (op, arg, _) in enumerate(pickletools.genops(io.BytesIO(data)), start=1):
            if op.name in _PUT_OPS and (not isinstance(arg, int) or not 0 <= arg < count):
                raise DataError(path, "pickle", f"{op.name} {arg}", f"memo index beyond the {count} opcodes read")
    except ValueError as e:
        raise DataError(path, "pickle", None, f"truncated or corrupt pickle: {e}") from None
    if count == 0:
        raise DataError(path, "pickle", None, "empty file")


_CONTAINERS = (np.ndarray, np.dtype, dict, list, tuple)


class _Converter:
    """Replaces guarded arrays by ordinary ones and re-checks loose dtypes, visiting each object once.

    Each container's expanded size (itself plus its members, counted through every shared
    reference as a consumer walking the result would meet them) is memoised with its conversion,
    so the work is linear in the unique objects while a bomb of shared references is measured.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.done: dict[int, tuple[Any, int]] = {}  # id(original) -> (converted, expanded size)
        self.keep: list[Any] = []  # originals stay alive so their ids are not reused
        self.open: set[int] = set()  # containers being converted (a revisit is a cycle)

    def __call__(self, obj: Any) -> Any:
        return self._convert(obj, 0)[0]

    def _convert(self, obj: Any, depth: int) -> tuple[Any, int]:
        if isinstance(obj, _GuardedArray):
            return obj.view(np.ndarray), 1
        if isinstance(obj, np.dtype):
            return _plain_dtype(self.path, obj), 1
        if not isinstance(obj, dict | list | tuple):
            return obj, 1  # str, bytes, numbers, None, numpy scalars, sets/frozensets (hashable members only)
        key = id(obj)
        if key in self.done:
            return self.done[key]
        if key in self.open:
            raise DataError(self.path, "pickle", type(obj).__name__, "a container holds itself; refused")
        if depth >= MAX_DEPTH:
            raise DataError(self.path, "pickle", depth, f"containers nested deeper than {MAX_DEPTH}; refused")
        self.open.add(key)
        size = 1
        out: Any
        if isinstance(obj, dict):
            out = {}
            for k, v in obj.items():
                (ck, nk), (cv, nv) = self._convert(k, depth + 1), self._convert(v, depth + 1)
                out[ck] = cv
                size += nk + nv
        elif not any(isinstance(v, _CONTAINERS) for v in obj):
            out, size = obj, 1 + len(obj)  # the common case (a polyline of float tuples): nothing to convert
        else:
            items = []
            for v in obj:
                cv, nv = self._convert(v, depth + 1)
                items.append(cv)
                size += nv
            out = items if isinstance(obj, list) else tuple(items)
        if size > MAX_EXPANDED:
            raise DataError(self.path, "pickle", f"{type(obj).__name__} of >{MAX_EXPANDED} elements",
                            "shared references expand beyond the element limit; refused")
        self.open.discard(key)
        self.done[key] = (out, size)
        self.keep.append(obj)
        return out, size


def safe_load_file(path: Path, file: IO[bytes]) -> object:
    """Unpickle an open binary file with the restricted rules (``path`` names it in errors)."""
    data = file.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise DataError(path, "file", f">{MAX_FILE_BYTES} bytes", "pickle too large; refused")
    _scan(path, data)
    try:
        raw = _unpickler_class(path)(io.BytesIO(data)).load()
        return _Converter(path)(raw)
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
