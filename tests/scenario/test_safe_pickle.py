"""The restricted unpickler: hostile pickles are refused before anything runs; plain data loads."""

from __future__ import annotations

import functools
import os
import pickle
import struct
import subprocess
import sys
import time
import types
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from diffplan.errors import DataError, UnsafePickleError
from diffplan.scenario.loaders import safe_pickle
from diffplan.scenario.loaders.safe_pickle import safe_load


class _Reduce:
    """An object that pickles as ``fn(*args)``: what an attacker would put in a file."""

    def __init__(self, fn: object, args: tuple[object, ...]) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        return self.fn, self.args


def _write(tmp_path: Path, obj: object, protocol: int = 4) -> Path:
    path = tmp_path / "sd_hostile.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def _refused(path: Path) -> UnsafePickleError:
    with pytest.raises(UnsafePickleError) as info:
        safe_load(path)
    err = info.value
    assert err.path == str(path)
    assert err.field == "global"
    return err


def test_os_system_is_refused_and_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "PWNED"
    path = _write(tmp_path, {"tracks": [_Reduce(os.system, (f"touch {marker}",))]})
    err = _refused(path)
    assert err.value in ("posix.system", "os.system")
    assert not marker.exists()
    assert "posix.system" in str(err) or "os.system" in str(err)


def test_builtins_eval_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "PWNED"
    path = _write(tmp_path, _Reduce(eval, (f"__import__('pathlib').Path({str(marker)!r}).touch()",)))
    assert _refused(path).value == "builtins.eval"
    assert not marker.exists()


def test_getattr_chain_is_refused(tmp_path: Path) -> None:
    # getattr(__import__("os"), "system")("touch ..."), written by hand in protocol 0 opcodes
    marker = tmp_path / "PWNED"
    path = tmp_path / "sd_getattr.pkl"
    path.write_bytes(b"cbuiltins\ngetattr\n(cbuiltins\n__import__\n(S'os'\ntRS'system'\ntR(S'touch "
                     + str(marker).encode() + b"'\ntR.")
    assert _refused(path).value == "builtins.getattr"
    assert not marker.exists()


def test_subprocess_and_partial_are_refused(tmp_path: Path) -> None:
    marker = tmp_path / "PWNED"
    path = _write(tmp_path, _Reduce(subprocess.Popen, (["touch", str(marker)],)))
    assert _refused(path).value == "subprocess.Popen"
    path = _write(tmp_path, _Reduce(functools.partial(os.system, f"touch {marker}"), ()))
    assert _refused(path).value == "functools.partial"
    assert not marker.exists()


def test_numpy_functions_other_than_reconstructors_are_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, _Reduce(np.load, (str(tmp_path / "x.npy"),)))
    assert _refused(path).value == "numpy.load"


def test_object_array_holding_a_hostile_object_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "PWNED"
    arr = np.empty(2, dtype=object)
    arr[0] = _Reduce(os.system, (f"touch {marker}",))
    arr[1] = "x"
    err = _refused(_write(tmp_path, {"state": arr}))
    assert err.value in ("posix.system", "os.system")
    assert not marker.exists()


def test_object_dtype_is_refused_even_with_plain_elements(tmp_path: Path) -> None:
    path = _write(tmp_path, np.array(["a", 1], dtype=object))
    with pytest.raises(UnsafePickleError) as info:
        safe_load(path)
    assert info.value.field == "dtype"
    assert info.value.value == "object"


def test_direct_ndarray_call_with_raw_buffer_is_refused(tmp_path: Path) -> None:
    # ndarray(shape, dtype=object, buffer=...) would read the bytes as object pointers
    path = _write(tmp_path, _Reduce(np.ndarray, ((2,), np.dtype("O"), b"A" * 16)))
    assert _refused(path).value == "numpy.ndarray"


def test_protocol_2_needs_codecs_and_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, {"a": np.arange(3.0)}, protocol=2)
    assert _refused(path).value == "_codecs.encode"


def test_persistent_ids_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "sd_pid.pkl"
    path.write_bytes(b"\x80\x04\x8c\x03abc\x94Q.")  # BINPERSID on the string "abc"
    with pytest.raises(UnsafePickleError) as info:
        safe_load(path)
    assert info.value.field == "persistent_id"


@pytest.mark.parametrize("protocol", [3, 4, 5])
def test_plain_data_round_trips(tmp_path: Path, protocol: int) -> None:
    data: dict[str, Any] = {
        "f8": np.arange(6.0).reshape(2, 3), "fortran": np.asfortranarray(np.arange(6).reshape(2, 3)),
        "empty": np.zeros((0, 3)), "str": np.array(["ab", "c"]), "bool": np.array([True, False]),
        "scalar": np.float64(2.5), "int": 7, "float": 0.1, "none": None, "flag": True, "bytes": b"\x00\x01",
        "tuple": (1, "a"), "set": {1, 2}, "frozen": frozenset({"x"}), "nested": [{"k": [1, 2]}],
    }
    out = safe_load(_write(tmp_path, data, protocol))
    assert isinstance(out, dict)
    assert out.keys() == data.keys()
    for key in ("f8", "fortran", "empty", "str", "bool"):
        assert type(out[key]) is np.ndarray
        assert out[key].dtype == data[key].dtype
        np.testing.assert_array_equal(out[key], data[key])
    assert out["fortran"].flags.f_contiguous
    assert isinstance(out["scalar"], np.float64) and out["scalar"] == 2.5
    for key in ("int", "float", "none", "flag", "bytes", "tuple", "set", "frozen", "nested"):
        assert out[key] == data[key]


def test_truncated_pickle_is_a_data_error(tmp_path: Path) -> None:
    whole = pickle.dumps({"a": np.arange(100.0), "b": "text"}, protocol=4)
    path = tmp_path / "sd_cut.pkl"
    path.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(DataError) as info:
        safe_load(path)
    assert not isinstance(info.value, UnsafePickleError)
    assert info.value.path == str(path)
    assert info.value.field == "pickle"


def test_missing_file_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError) as info:
        safe_load(tmp_path / "nope.pkl")
    assert info.value.field == "file"


def _assert_same(a: object, b: object, where: str = "") -> None:
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def test_every_shared_nuscenes_pickle_loads_like_the_standard_unpickler(data_root: Path) -> None:
    files = sorted((data_root / "nuscenes-mini").glob("sd_*.pkl"))
    assert len(files) == 8
    for path in files:
        with path.open("rb") as fh:
            reference = pickle.load(fh)  # the shared files are trusted: the standard loader is the reference
        _assert_same(safe_load(path), reference, path.name)


# ---------------------------------------------------------------- what real ScenarioNet datasets pickle

def test_scenario_description_and_defaultdict_become_plain_dicts(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # pickle a stand-in ScenarioDescription under metadrive's module path (metadrive itself is not installed)
    for name in ("metadrive", "metadrive.scenario", "metadrive.scenario.scenario_description"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    description = type("ScenarioDescription", (dict,), {"__module__": "metadrive.scenario.scenario_description"})
    sys.modules["metadrive.scenario.scenario_description"].ScenarioDescription = description  # type: ignore[attr-defined]
    counts: defaultdict[str, int] = defaultdict(int, {"VEHICLE": 40})
    data = description(id="x", metadata={"number_summary": {"each_type": counts}}, tracks={"1": np.arange(3.0)})
    path = _write(tmp_path, data)
    monkeypatch.delitem(sys.modules, "metadrive.scenario.scenario_description")  # loading must not need it
    out = safe_load(path)
    assert type(out) is dict and set(out) == {"id", "metadata", "tracks"}
    each = out["metadata"]["number_summary"]["each_type"]  # type: ignore[index]
    assert type(each) is dict and each == {"VEHICLE": 40}
    assert "metadrive" not in sys.modules or not hasattr(sys.modules["metadrive"], "scenario")


def test_defaultdict_factories_are_not_callable_on_their_own(tmp_path: Path) -> None:
    assert _refused(_write(tmp_path, _Reduce(int, ("12",)))).value == "builtins.int"
    assert _refused(_write(tmp_path, _Reduce(dict, ()))).value == "builtins.dict"
    marker = tmp_path / "PWNED"
    path = _write(tmp_path, defaultdict(functools.partial(os.system, f"touch {marker}")))
    assert _refused(path).value == "functools.partial"
    assert not marker.exists()


def test_every_shared_waymo_pickle_loads_like_a_trusting_unpickler(data_root: Path) -> None:
    class Trusting(pickle.Unpickler):  # the shared files are trusted: the reference maps the two classes
        def find_class(self, module: str, name: str) -> Any:
            if name == "ScenarioDescription":
                return dict
            return super().find_class(module, name)

    def plain(o: Any) -> Any:
        if isinstance(o, dict):
            return {k: plain(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return type(o)(plain(v) for v in o)
        return o

    files = sorted((data_root / "womd").glob("sd_*.pkl"))
    assert len(files) == 7
    for path in files:
        with path.open("rb") as fh:
            reference = plain(Trusting(fh).load())
        _assert_same(safe_load(path), reference, path.name)


# ---------------------------------------------------------------- resource bombs: refused fast, memory bounded

def _bomb_time(path: Path) -> DataError:
    start = time.perf_counter()
    with pytest.raises(DataError) as info:
        safe_load(path)
    # refused in well under a second on an idle machine; the bound leaves room for a loaded CI
    # machine and still catches the failure it guards against (such bombs hung for minutes)
    assert time.perf_counter() - start < 5.0
    assert info.value.path == str(path)
    assert "\n" not in str(info.value)
    return info.value


def _raw(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "sd_bomb.pkl"
    path.write_bytes(data)
    return path


def test_billion_laughs_list_is_refused_fast(tmp_path: Path) -> None:
    bomb: list[Any] = []
    for _ in range(30):
        bomb = [bomb] * 10  # 10^30 elements reachable, 30 unique lists
    path = _write(tmp_path, {"tracks": bomb})
    assert path.stat().st_size < 1000
    err = _bomb_time(path)
    assert err.field == "pickle" and "shared references" in err.reason


def test_billion_laughs_dict_is_refused_fast(tmp_path: Path) -> None:
    bomb: dict[str, Any] = {}
    for _ in range(30):
        bomb = {str(i): bomb for i in range(10)}
    path = _write(tmp_path, bomb)
    assert path.stat().st_size < 2000  # the keys are written once per level: 30 x 10 short strings
    assert "shared references" in _bomb_time(path).reason


def test_moderate_sharing_still_loads(tmp_path: Path) -> None:
    row = [np.arange(3.0)] * 4
    out = safe_load(_write(tmp_path, {"a": row, "b": row, "c": (row, row)}))
    assert isinstance(out, dict) and len(out["a"]) == 4
    assert type(out["c"][1][3]) is np.ndarray


def test_huge_array_shapes_are_refused_before_allocating(tmp_path: Path) -> None:
    reconstruct = np.ndarray.__reduce__(np.zeros(1))[0]  # numpy's own _reconstruct, as arrays pickle
    claim = _Reduce.__new__(_Reduce)
    claim.__reduce__ = lambda: (reconstruct, (np.ndarray, (0,), b"b"),  # type: ignore[method-assign]
                                (1, (10**6, 10**6), np.dtype("f8"), False, b""))
    err = _bomb_time(_write(tmp_path, claim))
    assert err.field == "ndarray shape" and err.value == (10**6, 10**6)
    frombuffer = np.zeros(1).__reduce_ex__(5)[0]  # numpy._core.numeric._frombuffer (protocol 5)
    err = _bomb_time(_write(tmp_path, _Reduce(frombuffer, (b"", np.dtype("u1"), (2**32, 2**32), "C"))))
    assert err.field == "ndarray shape"  # 2^64 elements: would wrap to 0 bytes in int64


def test_huge_declared_lengths_are_refused_before_allocating(tmp_path: Path) -> None:
    # BINBYTES8, BINUNICODE8 and BYTEARRAY8 claiming 10^12 bytes; LONG4 claiming 2^31 bytes
    for opcode in (b"\x8e", b"\x8d", b"\x96"):
        err = _bomb_time(_raw(tmp_path, b"\x80\x05" + opcode + struct.pack("<Q", 10**12) + b"abc."))
        assert err.field == "pickle" and "truncated or corrupt" in err.reason
    _bomb_time(_raw(tmp_path, b"\x80\x04\x8b" + struct.pack("<i", 2**31 - 1) + b"abc."))


def test_huge_memo_index_is_refused(tmp_path: Path) -> None:
    # LONG_BINPUT 2^31: the C unpickler would allocate and zero a 16 GB memo table
    err = _bomb_time(_raw(tmp_path, b"\x80\x04Nr" + struct.pack("<I", 2**31) + b"."))
    assert "memo index" in err.reason


def test_deep_nesting_and_cycles_are_refused(tmp_path: Path) -> None:
    depth = 100_000  # EMPTY_LIST x n, APPEND x n-1: the C unpickler builds it without recursion
    err = _bomb_time(_raw(tmp_path, b"\x80\x04" + b"]" * depth + b"a" * (depth - 1) + b"."))
    assert "nested deeper" in err.reason
    loop: list[Any] = []
    loop.append(loop)
    assert "holds itself" in _bomb_time(_write(tmp_path, {"a": loop})).reason


def test_oversized_file_is_refused_unread(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(safe_pickle, "MAX_FILE_BYTES", 100)
    err = _bomb_time(_write(tmp_path, {"a": np.zeros(100)}))
    assert err.field == "file" and "too large" in err.reason
