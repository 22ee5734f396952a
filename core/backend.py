"""Inference backends for the network's heads: torch, or ONNX Runtime on an export.

`SafePathNet.heads` (everything up to the kinematic decoder, which has a data-dependent
branch) exports to ONNX with dynamic batch, agent and map sizes. The export is made once
per set of weights and kept in the user's cache folder under the weights' hash (never
beside a checkpoint the user may not own), written to a temporary name and renamed. Before
a backend is used, its outputs are checked against torch's on a batch of frames of two
built-in scenes (different agent and map counts, so padding is exercised); a backend that
cannot be made or disagrees is not used: `auto` falls back to torch and says so in one
line, `onnx` asked for by name is an error.

torch stays for training and is the fallback; `auto` (the default) takes ONNX Runtime when
it is installed (`pip install "spn-viz[onnx]"`, which `make setup` does).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from core.errors import SpnVizError

BACKENDS = ("auto", "torch", "onnx")
FORMAT = 1  # bump when the export's inputs, outputs or method change: old files are ignored
INPUTS = (
    "sdv",
    "sdv_mask",
    "agents",
    "agents_mask",
    "agent_valid",
    "map",
    "map_mask",
    "map_valid",
    "sdv_state",
)
OUTPUTS = ("controls", "plan_logits", "agents", "agent_logits")
# agreement with torch on the check batch (network units: m, rad, jerk, curvature, logits);
# measured 2e-5 at most on the shipped weights
ATOL, RTOL = 1e-3, 1e-4
# what `check` covers (2: the batch and its first frame alone); a record of less is redone
CHECK = 2

# a batch of `collate`'s tensors -> the OUTPUTS, as torch tensors (`model.heads`) or numpy
# arrays (ONNX Runtime's, handed on without a conversion); readers take `np.asarray` of them
Heads = Callable[[dict[str, torch.Tensor]], dict[str, "torch.Tensor | np.ndarray"]]


class BackendError(SpnVizError):
    """An inference backend cannot be made (not installed, export failed, outputs differ)."""


def default_backend() -> str:
    """`$SPN_VIZ_BACKEND` (what the CLI's `--backend` sets, for this process and its
    workers), else "auto"."""
    name = os.environ.get("SPN_VIZ_BACKEND") or "auto"
    if name not in BACKENDS:
        raise BackendError(
            f"SPN_VIZ_BACKEND={name!r}: unknown backend (known: {', '.join(BACKENDS)})"
        )
    return name


def onnx_available() -> bool:
    """Whether ONNX Runtime and the exporter's onnxscript are installed (not imported: the
    exporter's import takes a second, and only an export needs it)."""
    from importlib.util import find_spec

    return all(find_spec(m) is not None for m in ("onnxruntime", "onnxscript"))


def cache_dir() -> Path:
    """`$SPN_VIZ_CACHE`, else `$XDG_CACHE_HOME/spn-viz`, else `~/.cache/spn-viz`."""
    if os.environ.get("SPN_VIZ_CACHE"):
        return Path(os.environ["SPN_VIZ_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "spn-viz"


def weights_key(model: torch.nn.Module) -> str:
    """A hash of the model's config and every weight: the export's name in the cache."""
    import onnxruntime

    h = hashlib.sha256()
    h.update(json.dumps(model.cfg.to_dict(), sort_keys=True).encode())
    h.update(f"{FORMAT} {torch.__version__} {onnxruntime.__version__}".encode())
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


class _HeadsModule(torch.nn.Module):
    """`model.heads` with positional inputs and a tuple out: what the exporter wants."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, sdv, sdv_mask, agents, agents_mask, agent_valid, map, map_mask, map_valid, sdv_state):  # fmt: skip
        xs = (sdv, sdv_mask, agents, agents_mask, agent_valid, map, map_mask, map_valid, sdv_state)
        out = self.model.heads(dict(zip(INPUTS, xs)))
        return tuple(out[k] for k in OUTPUTS)


def check_batch(cfg=None) -> dict[str, torch.Tensor]:
    """Frames of two built-in synthetic scenes in one padded batch: the set of frames a
    backend must agree with torch on (also the export's example input: a batch of several
    frames with more than one agent and map element, so no size is fixed to 1)."""
    from core.features import FeatureConfig, collate, featurize
    from core.sources import load_scene

    cfg = cfg or FeatureConfig()
    feats = []
    for uri, frames in (("synth:0", (12, 60, 140)), ("synth:33?family=curved_road", (30, 90))):
        scene = load_scene(uri)
        feats += [featurize(scene, f, cfg) for f in frames]
    return collate(feats)


def export(model: torch.nn.Module, path: Path, example: dict[str, torch.Tensor]) -> None:
    """Export `model.heads` to `path` (atomically), dynamic in batch, agents and map."""
    import warnings

    from torch.export import Dim

    b, a, e = Dim("batch", min=1, max=4096), Dim("agents", min=1), Dim("map", min=1)
    shapes = {
        "sdv": {0: b},
        "sdv_mask": {0: b},
        "agents": {0: b, 1: a},
        "agents_mask": {0: b, 1: a},
        "agent_valid": {0: b, 1: a},
        "map": {0: b, 1: e},
        "map_mask": {0: b, 1: e},
        "map_valid": {0: b, 1: e},
        "sdv_state": {0: b},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings(), _quiet():
            warnings.simplefilter("ignore")
            prog = torch.onnx.export(
                _HeadsModule(model).eval(),
                tuple(example[k] for k in INPUTS),
                input_names=list(INPUTS),
                output_names=[f"out_{k}" for k in OUTPUTS],
                dynamic_shapes=tuple(shapes[k] for k in INPUTS),
                dynamo=True,
                optimize=True,
                verbose=False,
            )
            prog.save(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class _quiet:
    """Silence the exporter's progress lines on stdout and its logger (a CLI's output stays
    the CLI's)."""

    def __enter__(self):
        import contextlib
        import io
        import logging

        self._stack = contextlib.ExitStack()
        self._stack.enter_context(contextlib.redirect_stdout(io.StringIO()))
        for name in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript"):
            lg = logging.getLogger(name)
            self._stack.callback(lg.setLevel, lg.level)
            lg.setLevel(logging.ERROR)
        return self

    def __exit__(self, *exc):
        self._stack.close()
        return False


# batches this small may run on one thread: for a small model a lone frame's forward is
# too short for a thread pool to pay for waking its workers (`benchmarks/bench_batch.py`,
# 2026-12-18, this 2-core machine, the shipped model: one frame 2.6 ms on one thread
# against 3.4 ms on two; two frames 5.3 against 6.1 ms; from four frames on the two threads
# are as fast or faster); for the `paper` model the pool pays even for one frame. Which is
# faster is measured once per export and thread count (`one_thread_is_faster`)
SINGLE_THREAD_BATCH = 3


class OnnxHeads:
    """`model.heads` run by ONNX Runtime (CPU provider, every graph optimisation), with as
    many threads as torch has in this process; with `one_thread_small`, batches of up to
    `SINGLE_THREAD_BATCH` frames on a one-thread session of the same file."""

    def __init__(self, path: Path, threads: int | None = None, one_thread_small: bool = False):
        threads = int(threads or torch.get_num_threads())
        self.path = path
        self.session = self._session(path, threads)
        self.single = self._session(path, 1) if one_thread_small and threads > 1 else self.session

    @staticmethod
    def _session(path: Path, threads: int):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        # no spinning between runs: the simulator's own work runs between two forwards, and
        # threads spinning for the next one take its cores (measured: with 2 threads a
        # closed loop took 2.7 s spinning, 1.3 s not)
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        """`collate`'s batch -> the OUTPUTS as float32 numpy arrays (no torch op on the way:
        a torch op on tiny tensors can wake torch's thread pool)."""
        feed = {k: np.ascontiguousarray(batch[k].numpy()) for k in INPUTS}
        small = batch["sdv"].shape[0] <= SINGLE_THREAD_BATCH
        out = (self.single if small else self.session).run(None, feed)
        return dict(zip(OUTPUTS, out))


def check(model: torch.nn.Module, heads: Heads, batch: dict[str, torch.Tensor]) -> float:
    """The largest disagreement of `heads` with torch's on `batch`; raises `BackendError`
    beyond `ATOL` + `RTOL` * |torch|."""
    worst = 0.0
    # the whole batch, and its first frame alone (the one-thread session's size)
    for b in (batch, {k: v[:1] for k, v in batch.items()}):
        with torch.no_grad():
            want = model.heads(b)
        got = heads(b)
        for k in OUTPUTS:
            w, g = want[k].numpy(), np.asarray(got[k])
            if w.shape != g.shape:
                raise BackendError(f"output {k} has shape {g.shape}, torch's {w.shape}")
            err = np.abs(w.astype(np.float64) - g)
            if not np.isfinite(g).all() or (err > ATOL + RTOL * np.abs(w)).any():
                raise BackendError(
                    f"output {k} differs from torch's by {float(np.nanmax(err)):.2g}"
                )
            worst = max(worst, float(err.max()) if err.size else 0.0)
    return worst


def one_thread_is_faster(heads: OnnxHeads, batch: dict[str, torch.Tensor]) -> bool:
    """Whether the first frame of `batch` alone runs faster on one thread than on the
    thread pool of `heads` (medians of 7 interleaved runs each, after one warm-up).
    `onnx_heads` records the answer beside the export's check; deleting that
    `.checked.json` measures it again."""
    import statistics
    import time

    one = {k: v[:1] for k, v in batch.items()}
    runs = {False: heads, True: OnnxHeads(heads.path, 1)}
    ts: dict[bool, list[float]] = {False: [], True: []}
    for h in runs.values():
        h(one)
    for _ in range(7):
        for k, h in runs.items():
            t = time.perf_counter()
            h(one)
            ts[k].append(time.perf_counter() - t)
    return statistics.median(ts[True]) < statistics.median(ts[False])


def _write_record(checked: Path, record: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=checked.name + ".", dir=checked.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(record, f)
    os.replace(tmp, checked)


def onnx_heads(model: torch.nn.Module, features=None, threads: int | None = None) -> OnnxHeads:
    """ONNX Runtime heads for `model` (fed by `features`, a `FeatureConfig`): the cached
    export (made now when missing), checked against torch on `check_batch`. Raises
    `BackendError` with the reason in one line."""
    if not onnx_available():
        raise BackendError(
            "ONNX Runtime is not installed (pip install 'spn-viz[onnx]' for onnxruntime, "
            "onnx and onnxscript)"
        )
    path = cache_dir() / "onnx" / f"safepathnet-{weights_key(model)}.onnx"
    threads = int(threads or torch.get_num_threads())
    hit = _SESSIONS.get((path, threads))
    if hit is not None and path.exists():  # one session per export and thread count
        return hit
    checked = path.with_suffix(".checked.json")
    batch = None
    heads = None
    if path.exists():
        try:
            heads = OnnxHeads(path, threads)
        except Exception:  # a cached file that does not load (truncated, corrupt): made anew
            path.unlink(missing_ok=True)
    if heads is None:
        try:
            batch = check_batch(features)
            export(model, path, batch)
            heads = OnnxHeads(path, threads)
        except Exception as e:  # the exporter and the runtime raise many kinds
            why = " ".join(str(e).split())[:200]
            raise BackendError(f"export to {path} failed: {why}") from None
    # checked once per export file (its hash recorded beside it); a file changed since is
    # checked again
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    try:
        record = json.loads(checked.read_text())
        done = record.get("sha256") == digest and record.get("check") == CHECK
    except (OSError, ValueError, AttributeError):
        done = False
    if not done:
        batch = batch if batch is not None else check_batch(features)
        worst = check(model, heads, batch)
        record = {"sha256": digest, "check": CHECK, "max_abs_error": worst, "atol": ATOL, "rtol": RTOL}  # fmt: skip
        _write_record(checked, record)
    # lone frames on one thread where that is measured faster (once per thread count)
    fast = record.get("one_thread_small")
    if not isinstance(fast, dict):
        fast = record["one_thread_small"] = {}
    if threads > 1 and not isinstance(fast.get(str(threads)), bool):
        batch = batch if batch is not None else check_batch(features)
        faster = one_thread_is_faster(heads, batch)
        if faster:  # the one-thread session checked too before it is used
            heads = OnnxHeads(path, threads, one_thread_small=True)
            check(model, heads, batch)
        fast[str(threads)] = faster
        _write_record(checked, record)
    elif threads > 1 and fast[str(threads)]:
        heads = OnnxHeads(path, threads, one_thread_small=True)
    _SESSIONS[(path, threads)] = heads
    return heads


# the process's sessions (ORT runs one session from many threads): every planner of one
# set of weights shares one, rather than each holding its own memory arena
_SESSIONS: dict[tuple[Path, int], OnnxHeads] = {}
_FORKED: list[OnnxHeads] = []


def _after_fork_in_child() -> None:
    """A forked worker makes sessions of its own: a session's thread pool does not survive
    a fork, and destroying the inherited object would wait on threads that are not there
    (a hang), so it is set aside, never used nor destroyed."""
    _FORKED.extend(_SESSIONS.values())
    _SESSIONS.clear()


def forget_sessions() -> None:
    """Destroy this process's sessions (before forking workers: none inherits a pool)."""
    _SESSIONS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def make_heads(
    model: torch.nn.Module,
    backend: str | None = None,
    features=None,
    threads: int | None = None,
) -> Heads:
    """The network's heads under `backend` ("auto", "torch" or "onnx"): "auto" is ONNX
    Runtime when installed and agreeing with torch, else torch (saying why in one line on
    stderr when it was installed but could not be used); None: `default_backend()`."""
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise BackendError(f"unknown backend {backend!r} (known: {', '.join(BACKENDS)})")
    if backend == "torch" or (backend == "auto" and not onnx_available()):
        return model.heads
    try:
        return onnx_heads(model, features, threads)
    except BackendError as e:
        if backend == "onnx":
            raise BackendError(f"--backend onnx: {e}") from None
        print(f"spn-viz: ONNX Runtime backend not used ({e}); using torch", file=sys.stderr)
        return model.heads
