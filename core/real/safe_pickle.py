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


class _Subtype:
    """What `numpy.ndarray` unpickles to: a name `_reconstruct` accepts as the array type,
    never a callable (called directly, `ndarray(shape)` would allocate before any check)."""

    def __repr__(self) -> str:
        return "numpy.ndarray"

    def __call__(self, *args, **kwargs):
        raise pickle.UnpicklingError(
            "refusing to call numpy.ndarray (arrays come from numpy's reconstructors, whose "
            "size is checked)"
        )


_NDARRAY = _Subtype()


def _reconstruct(subtype, shape, dtype):
    """numpy's array reconstructor, refusing a shape that would allocate beyond the limit."""
    if subtype is _NDARRAY:
        subtype = np.ndarray
    else:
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


def _of_scalars(typ):
    """`typ` (int, float, complex, str) called on scalars only: `str` of a shared list
    would expand it like a billion laughs, `int` of a long string would take quadratic
    time."""

    def make(*args):
        if len(args) > 2 or not all(
            isinstance(a, (int, float, complex, bool))
            or (isinstance(a, (str, bytes)) and len(a) <= 4096)
            for a in args
        ):
            raise pickle.UnpicklingError(f"refusing {typ.__name__}() of a non-scalar")
        return typ(*args)

    return make


def _of_containers(typ):
    """`typ` (list, tuple, set, ...) called on at most one container of at most the element
    limit (what a pickle may hold), never on a string (set(str) of a huge string)."""

    def make(*args):
        if len(args) > 1 or (args and not isinstance(args[0], (list, tuple, set, frozenset, dict))):
            raise pickle.UnpicklingError(f"refusing {typ.__name__}() of {type(args[0]).__name__}")
        return typ(*args)

    return make


_FACTORIES = (list, dict, set, tuple, int, float, str)
_CALLS = {t: (_of_containers if t in (list, dict, set, tuple, frozenset) else _of_scalars)(t)
          for t in (*_FACTORIES, frozenset, complex)}  # fmt: skip
_TYPE_OF = {w: t for t, w in _CALLS.items()}


def _defaultdict(factory=None, *args):
    factory = _TYPE_OF.get(factory, factory)
    if factory is not None and factory not in _FACTORIES:
        raise pickle.UnpicklingError(f"refusing a defaultdict whose factory is {factory!r}")
    if len(args) > 1 or (args and not isinstance(args[0], (dict, list, tuple))):
        raise pickle.UnpicklingError("refusing a defaultdict of anything but its items")
    return collections.defaultdict(factory, *args)


_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): _CALLS[set],
    ("builtins", "frozenset"): _CALLS[frozenset],
    ("builtins", "complex"): _CALLS[complex],
    ("builtins", "list"): _CALLS[list],
    ("builtins", "dict"): _CALLS[dict],
    ("builtins", "tuple"): _CALLS[tuple],
    ("builtins", "int"): _CALLS[int],
    ("builtins", "float"): _CALLS[float],
    ("builtins", "str"): _CALLS[str],
    ("collections", "OrderedDict"): _of_containers(collections.OrderedDict),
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
    busy: dict[int, list] = {}  # objects being counted, with their child containers
    stack: list[tuple[object, bool]] = [(obj, False)]
    while stack:
        x, done = stack.pop()
        i = id(x)
        if done:
            total = _own(x) + sum(memo[id(c)] for c in busy.pop(i))
            if total > limit:
                return limit + 1  # the whole is at least this part
            memo[i] = total
            continue
        if i in memo:
            continue
        if i in busy:
            return limit + 1  # a cycle: it expands without end
        if _own(x) > limit:
            return limit + 1  # one array or container already past it: no need to walk it
        kids = _children(x)
        busy[i] = kids
        stack.append((x, True))
        stack.extend((c, False) for c in kids if id(c) not in memo)
    return memo[id(obj)]


_BUILD_FROM_MARK = {"TUPLE", "LIST", "DICT", "FROZENSET"}
_ADD_FROM_MARK = {"APPENDS", "SETITEMS", "ADDITEMS"}
_EMPTY = {"EMPTY_TUPLE", "EMPTY_LIST", "EMPTY_DICT", "EMPTY_SET"}


def nesting_depth(data: bytes, limit: int) -> int:
    """How deeply the containers a pickle builds nest, found from its opcodes before
    anything is built (`limit + 1` as soon as it is passed). Hashing a tuple nested 10^6
    deep, as a dict key or a set item, recurses in C and crashes the process; this is
    checked first. Tuples and frozensets (the containers that are hashed) get their exact
    depth; a list or dict that grows after it was put in another container may be counted
    shallower there, which no hash can reach (they are unhashable)."""
    import pickletools

    stack: list[int] = []
    marks: list[int] = []
    memo: dict = {}
    deepest = 0
    for n_ops, (op, arg, _) in enumerate(pickletools.genops(data)):
        if n_ops >= limits.MAX_PICKLE_OPS:
            raise pickle.UnpicklingError(
                f"more than {limits.MAX_PICKLE_OPS} opcodes (a ScenarioNet scenario has tens "
                "of thousands)"
            )
        name = op.name
        if name == "MARK":
            marks.append(len(stack))
            continue
        if name in _BUILD_FROM_MARK or name in _ADD_FROM_MARK:
            m = marks.pop()
            d = 1 + max(stack[m:], default=0)
            del stack[m:]
            if name in _BUILD_FROM_MARK:
                stack.append(d)
            else:
                stack[-1] = max(stack[-1], d)
        elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            k = int(name[-1])
            d = 1 + max(stack[-k:])
            del stack[-k:]
            stack.append(d)
        elif name in _EMPTY:
            stack.append(1)
        elif name in ("APPEND", "SETITEM"):
            k = 1 if name == "APPEND" else 2
            d = 1 + max(stack[-k:])
            del stack[-k:]
            stack[-1] = max(stack[-1], d)
        elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[arg] = stack[-1]
        elif name == "MEMOIZE":
            memo[len(memo)] = stack[-1]
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            stack.append(memo.get(arg, 0))
        elif name in ("REDUCE", "NEWOBJ", "BUILD"):
            d = stack.pop()  # the arguments (or state) are what the result nests
            stack[-1] = max(stack[-1], d)
        elif name == "POP_MARK":
            del stack[marks.pop() :]
        elif name == "STOP":
            break
        else:  # every other opcode: its stack effect, scalars pushed at depth 0
            before = op.stack_before
            if pickletools.markobject in before:
                del stack[marks.pop() :]
            else:
                n = len(before)
                if n:
                    del stack[-n:]
            stack.extend([0] * len(op.stack_after))
        if stack and stack[-1] > deepest:
            deepest = stack[-1]
            if deepest > limit:
                return limit + 1
    return deepest


def load_pickle(path) -> object:
    """Unpickle `path` allowing numpy arrays and builtin containers only (SceneError otherwise)."""
    from core.fileio import read_input

    data = read_input(path, limits.MAX_PICKLE_BYTES, "a pickle", SceneError)
    try:
        depth = nesting_depth(data, limits.MAX_PICKLE_DEPTH)
    except pickle.UnpicklingError as e:
        raise SceneError(f"{path}: refused pickle ({e})") from None
    except Exception as e:  # opcodes pickletools cannot follow: not a pickle spn-viz reads
        raise SceneError(f"{path}: corrupt pickle ({type(e).__name__}: {e})") from None
    if depth > limits.MAX_PICKLE_DEPTH:
        raise SceneError(
            f"{path}: containers nested more than {limits.MAX_PICKLE_DEPTH} deep (a "
            "ScenarioNet scenario nests a few levels)"
        )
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
