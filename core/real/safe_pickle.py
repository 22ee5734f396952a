"""A restricted unpickler: builtin containers and numpy arrays only, never arbitrary code.

Allowed globals are the ones a ScenarioNet scenario needs and that cannot run code: numpy's
array and scalar reconstructors (the array's size checked before it is allocated), dtypes,
`collections.OrderedDict` and `defaultdict` (Waymo conversions hold them; their factory can
only be one of the allowed container types), builtin containers, and `_codecs.encode` for
latin-1 only (protocol-2 numpy pickles store their bytes that way). Everything else is
refused. After loading, the elements reachable from the result are counted (a shared object
each time it is reached), so a "billion laughs" pickle of shared lists is refused before a
reader walks it; the file's size is bounded too (`core.limits`).
"""

from __future__ import annotations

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
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def count_elements(obj: object, limit: int) -> int:
    """Elements reachable from `obj` (container items and array elements, a shared object
    counted each time it is reached), stopping as soon as the count passes `limit`."""
    count, stack = 0, [obj]
    while stack:
        x = stack.pop()
        if isinstance(x, np.ndarray):
            count += x.size
            if x.dtype.kind == "O":
                stack.extend(x.ravel().tolist())
        elif isinstance(x, dict):
            count += len(x)
            stack.extend(x.values())
        elif isinstance(x, (list, tuple, set, frozenset)):
            count += len(x)
            stack.extend(x)
        else:
            count += 1
        if count > limit:
            return count
    return count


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
