"""Reading files that may come from someone else: regular files of bounded size, pickles that cannot run code.

Run folders, checkpoints, builds and published data travel between people; opening one must never run code,
corrupt memory, exhaust memory or hang. Two pieces serve every reader of atomlib:

* :func:`read_regular_file` reads a regular file of at most ``limit_bytes`` (a FIFO, a device, a folder or a
  larger file is refused, naming the file and the limit, without opening it for reading first).
* :func:`restricted_loads` unpickles with an allow-list: plain Python containers and scalars, numpy arrays,
  scalars and dtypes rebuilt from plain dtypes this module chose (never an object field from pickle state), numpy's
  random generators, and, only where the caller names them, classes from given modules or packages (the
  simulator's own state, for checkpoints and builds; this module names none itself). Before anything is built the opcode stream is scanned for the
  nesting depth and the expanded size (shared references counted each time), so a deeply nested key or a
  "billion laughs" of memo references is refused instead of overflowing the C stack or the memory.
"""

from __future__ import annotations

import codecs
import io
import os
import pickle
import pickletools
import stat
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

__all__ = ["MAX_DEPTH", "MAX_ITEMS", "UnsafeFileError", "read_regular_file", "restricted_loads"]

MAX_DEPTH = 100
"""Deepest container nesting a pickle may build (the simulator's state needs about 10)."""
MAX_ITEMS = 10_000_000
"""Most objects a pickle may expand to, counting every reference to a shared object."""


class UnsafeFileError(ValueError):
    """A file is not a regular file, is too large, or holds a pickle this module refuses; the message names it."""


def read_regular_file(path: str | os.PathLike, limit_bytes: int, what: str = "file") -> bytes:
    """The bytes of the regular file ``path`` (symlinks followed), at most ``limit_bytes`` of them.

    Raises :class:`UnsafeFileError` for a FIFO, device, socket or folder (checked before opening, so a FIFO
    does not block) and for a file larger than ``limit_bytes``; ``FileNotFoundError`` when it does not exist.
    """
    p = Path(path)
    st = os.stat(p)
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file (FIFO, device or socket)"
        raise UnsafeFileError(f"{what} {p} is {kind}; only regular files are read")
    if st.st_size > limit_bytes:
        raise UnsafeFileError(f"{what} {p} is {st.st_size} bytes, more than the {limit_bytes}-byte limit")
    # O_NONBLOCK: should the path have been swapped for a FIFO since the stat, opening does not wait for a writer.
    fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise UnsafeFileError(f"{what} {p} is not a regular file; only regular files are read")
        data = f.read(limit_bytes + 1)
    if len(data) > limit_bytes:
        raise UnsafeFileError(f"{what} {p} is more than the {limit_bytes}-byte limit")
    return data


# -- the opcode scan ----------------------------------------------------------------------------------------
class _Slot:
    __slots__ = ("depth", "items")

    def __init__(self, depth: int = 0, items: int = 1) -> None:
        self.depth, self.items = depth, items


_MARK = object()
_IN_PLACE = {"APPEND", "APPENDS", "SETITEM", "SETITEMS", "ADDITEMS", "BUILD"}
_PUT = {"PUT", "BINPUT", "LONG_BINPUT"}
_GET = {"GET", "BINGET", "LONG_BINGET"}


def _scan(data: bytes, where: str) -> None:
    """Refuse a pickle nesting deeper than :data:`MAX_DEPTH` or expanding to more than :data:`MAX_ITEMS`."""
    stack: list[Any] = []
    memo: dict[Any, _Slot] = {}

    def pop() -> Any:
        if not stack:
            raise UnsafeFileError(f"{where}: malformed pickle (stack underflow)")
        return stack.pop()

    def pop_mark() -> list[_Slot]:
        out = []
        while True:
            x = pop()
            if x is _MARK:
                return out
            out.append(x)

    try:
        for op, arg, _pos in pickletools.genops(data):
            name = op.name
            if name in ("PROTO", "FRAME", "STOP"):
                continue
            if name == "MARK":
                stack.append(_MARK)
            elif name == "POP":
                pop()
            elif name == "POP_MARK":
                pop_mark()
            elif name == "DUP":
                stack.append(stack[-1] if stack else _Slot())
            elif name in _PUT or name == "MEMOIZE":
                if stack and stack[-1] is not _MARK:
                    memo[len(memo) if name == "MEMOIZE" else arg] = stack[-1]
            elif name in _GET:
                if arg not in memo:
                    raise UnsafeFileError(f"{where}: malformed pickle (memo key {arg!r} unknown)")
                stack.append(memo[arg])
            else:
                before = op.stack_before
                popped: list[_Slot] = []
                sliced: list[_Slot] = []
                for kind in reversed(before):
                    if kind is pickletools.stackslice:
                        sliced = pop_mark()
                    elif kind is pickletools.markobject:
                        continue
                    else:
                        popped.append(pop())
                popped = [x for x in popped if x is not _MARK]
                if name in _IN_PLACE:
                    container, *vals = popped[::-1] if popped else [_Slot()]
                    vals = vals + sliced
                    deepest = max((v.depth for v in vals), default=-1) + 1
                    container.depth = max(container.depth, deepest)
                    container.items += sum(v.items for v in vals)
                    stack.append(container)
                    slot = container
                elif op.stack_after:
                    kids = popped + sliced
                    slot = _Slot(max((k.depth for k in kids), default=-1) + 1 if kids else 0,
                                 1 + sum(k.items for k in kids))
                    stack.append(slot)
                else:
                    continue
                if slot.depth > MAX_DEPTH:
                    raise UnsafeFileError(f"{where}: pickle nests deeper than {MAX_DEPTH} levels")
                if slot.items > MAX_ITEMS:
                    raise UnsafeFileError(f"{where}: pickle expands to more than {MAX_ITEMS} objects "
                                          "(shared references counted each time)")
    except (ValueError, IndexError) as exc:
        if isinstance(exc, UnsafeFileError):
            raise
        raise UnsafeFileError(f"{where}: truncated or corrupt pickle ({type(exc).__name__}: {str(exc)[:200]})") from None


# -- the unpickler ------------------------------------------------------------------------------------------
_PLAIN_KINDS = "biufcUS"
_BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "int", "float", "bool", "str", "bytes", "complex",
             "bytearray"}
_NUMPY_SCALARS = {"float16", "float32", "float64", "longdouble", "int8", "int16", "int32", "int64", "uint8",
                  "uint16", "uint32", "uint64", "bool_", "complex64", "complex128", "str_", "bytes_"}
_RANDOM = {("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
           ("numpy.random._pickle", "__randomstate_ctor"), ("numpy.random._pcg64", "PCG64"),
           ("numpy.random._mt19937", "MT19937"), ("numpy.random.bit_generator", "SeedSequence"),
           ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence")}
_NUMPY_CORE = ("numpy.core", "numpy._core")


def _plain_dtype(dt: Any, where: str, allow_object: bool = False) -> np.dtype:
    """A fresh dtype of a plain kind (bool, integer, float, complex, fixed-width text) equal to ``dt``."""
    if not isinstance(dt, np.dtype):
        raise UnsafeFileError(f"{where}: array dtype is a {type(dt).__name__}, not a numpy dtype")
    if dt.fields is not None or dt.subdtype is not None:
        raise UnsafeFileError(f"{where}: structured or sub-array dtypes are refused")
    if dt.kind == "O" and allow_object:
        return np.dtype(object)
    if dt.kind not in _PLAIN_KINDS:
        raise UnsafeFileError(f"{where}: dtype kind {dt.kind!r} is refused; allowed: bool, integer, float, "
                              "complex, fixed-width text")
    return np.dtype(dt.str)


class _PendingArray:
    """What numpy's ``_reconstruct`` returns here: an array is built only from the BUILD state, checked."""

    __slots__ = ("array",)

    def __init__(self) -> None:
        self.array: np.ndarray | None = None


def _array_from_state(state: Any, where: str) -> np.ndarray:
    if not (isinstance(state, tuple) and len(state) == 5 and isinstance(state[1], tuple)):
        raise UnsafeFileError(f"{where}: malformed ndarray state")
    _version, shape, dt, fortran, raw = state
    if not all(type(n) is int and 0 <= n < 2**40 for n in shape) or len(shape) > 32:
        raise UnsafeFileError(f"{where}: malformed ndarray shape")
    dtype = _plain_dtype(dt, where, allow_object=True)
    count = 1
    for n in shape:
        count *= n
    order = "F" if fortran else "C"
    if dtype.kind == "O":
        if not isinstance(raw, list) or len(raw) != count:
            raise UnsafeFileError(f"{where}: an object array's data must be a list of {count} items")
        out = np.empty(count, dtype=object)
        for i, v in enumerate(raw):
            out[i] = v
        return out.reshape(shape, order=order)
    if not isinstance(raw, (bytes, bytearray)):
        raise UnsafeFileError(f"{where}: array data must be bytes, got {type(raw).__name__}")
    if len(raw) != count * dtype.itemsize:
        raise UnsafeFileError(f"{where}: array declares {count} × {dtype.itemsize} bytes, holds {len(raw)}")
    return np.frombuffer(bytes(raw), dtype=dtype).reshape(shape, order=order).copy(order="K")


def _safe_frombuffer(where: str):
    def frombuffer(buf, dtype, shape, order):
        d = _plain_dtype(dtype, where)
        if not isinstance(shape, tuple) or not all(type(n) is int and n >= 0 for n in shape):
            raise UnsafeFileError(f"{where}: malformed array shape")
        return np.frombuffer(bytes(buf), dtype=d).reshape(shape, order="F" if order == "F" else "C").copy(order="K")
    return frombuffer


def _safe_scalar(where: str):
    def scalar(dtype, raw=None):
        d = _plain_dtype(dtype, where)
        if not isinstance(raw, bytes) or len(raw) != d.itemsize:
            raise UnsafeFileError(f"{where}: malformed numpy scalar")
        return np.frombuffer(raw, dtype=d)[0]
    return scalar


def _safe_dtype(where: str):
    def dtype(obj, align=False, copy=False):
        if not isinstance(obj, str) or len(obj) > 8:
            raise UnsafeFileError(f"{where}: dtype {str(obj)[:40]!r} is refused")
        d = np.dtype(obj)
        if d.fields is not None or d.subdtype is not None or (d.kind not in _PLAIN_KINDS and d.kind != "O"):
            raise UnsafeFileError(f"{where}: dtype {obj!r} is refused")
        return d
    return dtype


def _latin1(text, encoding="latin1"):
    """``_codecs.encode`` as protocols 0–2 use it for bytes: str → latin-1 bytes, nothing else."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafeFileError("only _codecs.encode(text, 'latin1') is allowed")
    return codecs.encode(text, "latin1")


def _admitted(module: str, prefixes: tuple[str, ...]) -> bool:
    """``module`` is one of ``prefixes`` or, for a prefix ending in ".", inside that package (never the
    simulator's twins of hardware, which open sockets and files)."""
    if "twins" in module.split("."):
        return False
    return any(module == p or (p.endswith(".") and module.startswith(p)) for p in prefixes)


class _Unpickler(pickle._Unpickler):
    """The pure-Python unpickler with an allow-list and checked numpy arrays and dtypes."""

    dispatch: ClassVar[dict] = dict(pickle._Unpickler.dispatch)

    def __init__(self, data: bytes, where: str, class_prefixes: tuple[str, ...]) -> None:
        super().__init__(io.BytesIO(data))
        self.where = where
        self.class_prefixes = class_prefixes

    def find_class(self, module: str, name: str):
        w = self.where
        if module == "builtins" and name in _BUILTINS:
            return super().find_class(module, name)
        if module == "collections" and name == "OrderedDict":
            return super().find_class(module, name)
        if module == "_codecs" and name == "encode":
            return _latin1
        if module == "numpy" and name in ("dtype",):
            return _safe_dtype(w)
        if module == "numpy" and name == "ndarray":
            return np.ndarray
        if module == "numpy" and name in _NUMPY_SCALARS:
            return getattr(np, name)
        if module in {f"{c}.multiarray" for c in _NUMPY_CORE}:
            if name == "_reconstruct":
                return lambda cls, shape, typecode: _PendingArray()
            if name == "scalar":
                return _safe_scalar(w)
        if module in {f"{c}.numeric" for c in _NUMPY_CORE} and name == "_frombuffer":
            return _safe_frombuffer(w)
        if (module, name) in _RANDOM:
            return super().find_class(module, name)
        if _admitted(module, self.class_prefixes):
            obj = super().find_class(module, name)
            if isinstance(obj, type):
                return obj
        allowed = "plain containers and scalars, numpy arrays" + (
            f", classes of {', '.join(self.class_prefixes)}" if self.class_prefixes else "")
        raise UnsafeFileError(f"{w}: refusing to unpickle {module[:80]}.{name[:80]}; allowed: {allowed}")

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if isinstance(inst, _PendingArray):
            inst.array = _array_from_state(state, self.where)
            self.stack[-1] = inst.array
            return
        if isinstance(inst, np.ndarray):
            raise UnsafeFileError(f"{self.where}: BUILD on an existing array is refused")
        if isinstance(inst, np.dtype):
            if not (isinstance(state, tuple) and len(state) in (8, 9) and state[1] in ("<", ">", "|", "=")
                    and state[2] is None and state[3] is None and state[4] is None):
                raise UnsafeFileError(f"{self.where}: malformed or structured dtype state")
            self.stack[-1] = inst.newbyteorder(state[1]) if state[1] in "<>" else inst
            return
        self.stack.append(state)
        pickle._Unpickler.load_build(self)

    dispatch[pickle.BUILD[0]] = load_build

    def _resolve(self) -> None:
        v = self.stack[-1]
        if isinstance(v, _PendingArray):
            if v.array is None:
                raise UnsafeFileError(f"{self.where}: reference to an array before its data")
            self.stack[-1] = v.array

    def load_get(self):
        pickle._Unpickler.load_get(self)
        self._resolve()

    def load_binget(self):
        pickle._Unpickler.load_binget(self)
        self._resolve()

    def load_long_binget(self):
        pickle._Unpickler.load_long_binget(self)
        self._resolve()

    dispatch[pickle.GET[0]] = load_get
    dispatch[pickle.BINGET[0]] = load_binget
    dispatch[pickle.LONG_BINGET[0]] = load_long_binget

    def persistent_load(self, pid):
        raise UnsafeFileError(f"{self.where}: persistent references are refused")


def restricted_loads(data: bytes, where: str, class_prefixes: Iterable[str] = ()) -> Any:
    """Unpickle ``data`` admitting only plain data, numpy arrays/dtypes/generators and classes whose module
    starts with one of ``class_prefixes``; :class:`UnsafeFileError` names ``where`` and what was refused."""
    if not isinstance(data, (bytes, bytearray)):
        raise UnsafeFileError(f"{where}: expected pickled bytes, got {type(data).__name__}")
    data = bytes(data)
    _scan(data, where)
    try:
        obj = _Unpickler(data, where, tuple(class_prefixes)).load()
    except UnsafeFileError:
        raise
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OverflowError, MemoryError, RecursionError, struct.error) as exc:
        raise UnsafeFileError(f"{where}: truncated or corrupt pickle ({type(exc).__name__}: {str(exc)[:200]})") from None
    if isinstance(obj, _PendingArray):
        raise UnsafeFileError(f"{where}: an array without its data")
    return obj

