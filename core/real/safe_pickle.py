"""A restricted unpickler: builtin containers and numpy arrays only, never arbitrary code.

Allowed globals are the ones a ScenarioNet scenario needs and that cannot run code: numpy's
array and scalar reconstructors of every pickle protocol (an array's size checked before it
is allocated), dtypes,
`collections.OrderedDict` and `defaultdict` (Waymo conversions hold them; their factory can
only be one of the allowed container types), builtin containers, and `_codecs.encode` for
latin-1 only (protocol-2 numpy pickles store their bytes that way). Everything else is
refused. After loading, the elements reachable from the result are counted (a shared object
each time it is reached), so a "billion laughs" pickle of shared lists is refused before a
reader walks it; the file's size is bounded too (`core.limits`).
"""

from __future__ import annotations

import _compat_pickle
import codecs
import collections
import io
import pickle

import numpy as np

from core import limits
from core.errors import SceneError

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover
    from numpy.core import multiarray as _multiarray


def _reconstruct(subtype, shape, dtype):
    """numpy's array reconstructor, refusing a shape that would allocate beyond the limit."""
    if subtype is not np.ndarray:
        raise pickle.UnpicklingError(f"refusing to reconstruct {subtype!r}")
    dims = (shape,) if isinstance(shape, int) else tuple(shape)
    if not all(isinstance(d, int) and d >= 0 for d in dims):
        raise pickle.UnpicklingError(f"bad array shape {shape!r}")
    nbytes = int(np.prod(dims, dtype=object)) * np.dtype(dtype).itemsize
    if nbytes > limits.MAX_PICKLE_BYTES:
        raise pickle.UnpicklingError(f"an array of {nbytes} bytes is beyond the limit")
    return _multiarray._reconstruct(subtype, dims, dtype)


def _frombuffer(buf, dtype, shape, order="C"):
    """numpy's protocol-5 array reconstructor: the array must fit its buffer exactly."""
    dtype = np.dtype(dtype)
    dims = tuple(shape)
    if not isinstance(buf, (bytes, bytearray, memoryview, pickle.PickleBuffer)):
        raise pickle.UnpicklingError(f"an array buffer of type {type(buf).__name__}")
    if not all(isinstance(d, int) and d >= 0 for d in dims) or order not in ("C", "F"):
        raise pickle.UnpicklingError(f"bad array shape {shape!r} or order {order!r}")
    if int(np.prod(dims, dtype=object)) * dtype.itemsize != memoryview(buf).nbytes:
        raise pickle.UnpicklingError("an array's shape does not match its buffer")
    return np.frombuffer(buf, dtype).reshape(dims, order=order)


def _latin1(obj, encoding="utf-8", errors="strict"):
    """`_codecs.encode` as protocol-2 numpy pickles use it: str -> latin-1 bytes, nothing else."""
    if not isinstance(obj, str) or codecs.lookup(encoding).name != "iso8859-1":
        raise pickle.UnpicklingError(f"refusing _codecs.encode with encoding {encoding!r}")
    return obj.encode("latin-1", errors="strict")


_FACTORIES = (list, dict, set, tuple, int, float, str)


def _defaultdict(factory=None, *args):
    if factory is not None and factory not in _FACTORIES:
        raise pickle.UnpicklingError(f"refusing a defaultdict whose factory is {factory!r}")
    return collections.defaultdict(factory, *args)


_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "list"): list,
    ("builtins", "dict"): dict,
    ("builtins", "tuple"): tuple,
    ("builtins", "int"): int,
    ("builtins", "float"): float,
    ("builtins", "str"): str,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("collections", "defaultdict"): _defaultdict,
    ("_codecs", "encode"): _latin1,
}


class RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        # protocol < 3 writes Python 2 names: map them as pickle's own find_class does
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


_CONTAINERS = (dict, list, tuple, set, frozenset, np.ndarray)


def _children(x: object) -> list:
    """The containers among x's items (scalars are counted as items of x)."""
    if isinstance(x, np.ndarray):
        items = x.ravel().tolist() if x.dtype.kind == "O" else []
    elif isinstance(x, dict):
        items = x.values()
    elif isinstance(x, (list, tuple, set, frozenset)):
        items = x
    else:
        return []
    return [c for c in items if isinstance(c, _CONTAINERS)]


def _own(x: object) -> int:
    if isinstance(x, np.ndarray):
        return x.size
    if isinstance(x, (dict, list, tuple, set, frozenset)):
        return len(x)
    return 1


def count_elements(obj: object, limit: int) -> int:
    """Elements reachable from `obj`: container items and array elements, a shared object
    counted each time it is reached (so shared lists count as the tree they expand to).
    Each distinct object is visited once; the count saturates at `limit + 1`, which is also
    the answer for a reference cycle."""
    memo: dict[int, int] = {}
    busy: set[int] = set()
    stack: list[tuple[object, bool]] = [(obj, False)]
    while stack:
        x, done = stack.pop()
        i = id(x)
        if done:
            total = _own(x) + sum(memo[id(c)] for c in _children(x))
            memo[i] = min(total, limit + 1)
            busy.discard(i)
            continue
        if i in memo:
            continue
        if i in busy:
            return limit + 1  # a cycle: it expands without end
        busy.add(i)
        stack.append((x, True))
        stack.extend((c, False) for c in _children(x) if id(c) not in memo)
    return memo[id(obj)]


def load_pickle(path) -> object:
    """Unpickle `path` allowing numpy arrays and builtin containers only (SceneError otherwise)."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, io.SEEK_END)
            if size > limits.MAX_PICKLE_BYTES:
                raise SceneError(
                    f"{path}: {size} bytes, more than the limit of {limits.MAX_PICKLE_BYTES}"
                )
            f.seek(0)
            data = f.read()
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, not a pickle") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot read ({e.strerror})") from None
    try:
        obj = RestrictedUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as e:
        raise SceneError(f"{path}: unsafe or corrupt pickle ({e})") from None
    except (
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
        OverflowError,
        RecursionError,
        MemoryError,
        UnicodeError,
        LookupError,
    ) as e:
        raise SceneError(f"{path}: corrupt pickle ({type(e).__name__}: {e})") from None
    if count_elements(obj, limits.MAX_PICKLE_ELEMENTS) > limits.MAX_PICKLE_ELEMENTS:
        raise SceneError(
            f"{path}: more than {limits.MAX_PICKLE_ELEMENTS} elements reachable (shared "
            "references that would expand without bound?)"
        )
    return obj
