"""Checkpoints: weights as safetensors, the config as JSON (inside the file's metadata and
beside it). Nothing is ever unpickled: a pickle or torch.save file is refused."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import save_file

from core import limits
from core.errors import CheckpointError
from core.fileio import atomic_path
from core.model import ModelConfig, SafePathNet, num_parameters

WEIGHTS_DIR = Path(__file__).parent / "weights"
PRETRAINED = WEIGHTS_DIR / "spn_small.safetensors"
PRETRAINED_VERSION = "v24"
"""The shipped checkpoint's name in the README and its model card (`weights/MODEL_CARD.md`)."""
OPTIMIZER_PREFIX = "optimizer/"
"""Training checkpoints keep the optimizer's state in the same file under this prefix, so
weights and optimizer are one atomic unit; models ignore these tensors."""


def _atomic(path: Path, write) -> None:
    with atomic_path(path) as tmp:
        write(str(tmp))


def save_checkpoint(
    path: str | os.PathLike,
    model: SafePathNet,
    info: dict | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> Path:
    """Write `model` to `path` (.safetensors), with the optimizer's state in the same file
    when given (one rename: weights and optimizer can never disagree), then `path` with
    .json, a copy of the metadata for people (`write_side_json`)."""
    path = Path(path)
    meta = {"config": model.cfg.to_dict(), **(info or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if optimizer is not None:
        ot, meta["optimizer"] = optimizer_state(optimizer)
        tensors.update({OPTIMIZER_PREFIX + k: v.cpu().contiguous() for k, v in ot.items()})
    _atomic(path, lambda p: save_file(tensors, p, metadata={"spn_viz": json.dumps(meta)}))
    write_side_json(path, meta)
    return path


def write_side_json(path: Path, meta: dict) -> Path:
    """`path` with .json: the checkpoint's metadata (its optimizer part left out)."""
    side = {k: v for k, v in meta.items() if k != "optimizer"}
    out = Path(path).with_suffix(".json")
    _atomic(out, lambda p: Path(p).write_text(json.dumps(side, indent=2) + "\n"))
    return out


def optimizer_state(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer's state as flat tensors `PARAM.KEY` and its param groups."""
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"{pid}.{k}"] = torch.as_tensor(v).clone()
    return tensors, {"param_groups": sd["param_groups"]}


def load_optimizer_state(
    path: Path, opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict
) -> None:
    """Restore `opt` from a checkpoint written with `save_checkpoint(..., optimizer=)`."""
    if "optimizer" not in meta:
        raise CheckpointError(
            f"{path}: holds no optimizer state, so training cannot resume from it "
            "(pass --fresh to start over, or --init to fine-tune from it)"
        )
    state: dict[int, dict] = {}
    try:
        for key, v in tensors.items():
            if key.startswith(OPTIMIZER_PREFIX):
                pid, k = key[len(OPTIMIZER_PREFIX) :].split(".", 1)
                state.setdefault(int(pid), {})[k] = v
        opt.load_state_dict({"state": state, "param_groups": meta["optimizer"]["param_groups"]})
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: optimizer state does not fit this model ({e})") from None


MAX_HEADER_BYTES = 100 * 2**20
"""Size of a safetensors header (the JSON that lists the tensors and holds the metadata)."""


def _read(path: Path, weights: bool) -> tuple[bytes, dict]:
    """A checkpoint's bytes (its header only, without `weights`) and its spn_viz metadata,
    read by the one way to open a user's file; anything that is not a safetensors file of
    spn-viz is refused, a pickle named for what it is."""
    from core.fileio import open_input, parse_json

    if not (path.exists() or path.is_symlink()):
        raise CheckpointError(f"{path}: no such checkpoint")
    with open_input(path, limits.MAX_CHECKPOINT_BYTES, "a .safetensors checkpoint",
                    CheckpointError) as f:  # fmt: skip
        size = os.fstat(f.fileno()).st_size
        head = f.read(9)
        n = struct.unpack("<Q", head[:8])[0] if len(head) == 9 else 0
        if not (0 < n <= min(size - 8, MAX_HEADER_BYTES) and head[8:9] == b"{"):
            if (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")) or (
                head[:4] == b"PK\x03\x04"
            ):
                raise CheckpointError(
                    f"{path}: is a pickle / torch.save file; spn-viz loads safetensors only"
                )
            raise CheckpointError(f"{path}: not a safetensors file (bad header)")
        header = head[8:] + f.read(n - 1)
        data = head[:8] + header + f.read(size - 8 - n) if weights else b""
    h = parse_json(header, str(path), "a safetensors header", CheckpointError)
    md = h.get("__metadata__") if isinstance(h, dict) else None
    if not isinstance(md, dict) or not isinstance(md.get("spn_viz"), str):
        raise CheckpointError(f"{path}: no spn_viz metadata (not an spn-viz checkpoint)")
    meta = parse_json(md["spn_viz"], str(path), "spn_viz metadata", CheckpointError)
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: spn_viz metadata is not an object")
    _check_meta(meta, path)
    return data, meta


def _check_meta(meta: dict, path: Path) -> None:
    """The metadata's fields that spn-viz reads, each of its type (`CheckpointError` naming
    the field); free text is bounded and holds no control characters (it reaches terminals
    and recordings)."""
    from core.errors import SpnVizError

    try:
        _fields(meta, path)
    except CheckpointError:
        raise
    except SpnVizError as e:
        raise CheckpointError(str(e)) from None


def _fields(meta: dict, path: Path) -> None:
    from core.schema import Check

    c = Check(f"{path}: spn_viz metadata")
    for k in ("config", "optimizer", "train", "features"):
        if k in meta:
            c.obj(meta[k], k, 1_000)
    if "optimizer" in meta:
        c.items(
            c.key(meta["optimizer"], "param_groups", "optimizer"), "optimizer.param_groups", 1_000
        )
    if "epoch" in meta:
        c.integer(meta["epoch"], "epoch", 0, 10**6)
    if "history" in meta:
        for i, h in enumerate(c.items(meta["history"], "history", 10**5)):
            c.obj(h, f"history[{i}]", 1_000)
    for k in ("trained_on", "val_on"):
        if k in meta:
            c.text(meta[k], k)


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, metadata) of a checkpoint, validated but not yet put into a model."""
    from safetensors.torch import load

    path = Path(path)
    data, meta = _read(path, weights=True)
    try:
        tensors = load(data)
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: corrupt safetensors file ({e})") from e
    return dict(sorted(tensors.items())), meta  # by name, as safetensors' load_file gives


def read_metadata(path: str | os.PathLike) -> dict:
    """A checkpoint's spn_viz metadata, without loading its weights."""
    return _read(Path(path), weights=False)[1]


def read_config(path: str | os.PathLike) -> ModelConfig:
    """The model config stored in a checkpoint's metadata (no weights are loaded)."""
    meta = read_metadata(path)
    try:
        return ModelConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: no readable model config ({e})") from None


def load_model(
    path: str | os.PathLike, config: ModelConfig | None = None
) -> tuple[SafePathNet, dict]:
    """The model stored at `path` (in eval mode) and its metadata.

    config: if given, the checkpoint's config must equal it.
    """
    tensors, meta = read_checkpoint(path)
    tensors = {k: v for k, v in tensors.items() if not k.startswith(OPTIMIZER_PREFIX)}
    try:
        if not isinstance(meta.get("config"), dict):
            raise ValueError("no config object")
        cfg = ModelConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad config in metadata ({e})") from None
    if config is not None and config != cfg:
        a, b = cfg.to_dict(), config.to_dict()
        diff = ", ".join(f"{k} {a[k]!r} here, {b[k]!r} wanted" for k in a if a[k] != b[k])
        raise CheckpointError(
            f"{path}: config {cfg.name!r} does not match the requested {config.name!r} ({diff})"
        )
    # the config is bounded; check it against the tensors on the meta device (no memory)
    # before anything is allocated for real
    with torch.device("meta"):
        skeleton = SafePathNet(cfg)
    if num_parameters(skeleton) > limits.MAX_PARAMETERS:
        raise CheckpointError(
            f"{path}: config {cfg.name!r} has {num_parameters(skeleton)} parameters, "
            f"more than the limit {limits.MAX_PARAMETERS}"
        )
    want = skeleton.state_dict()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise CheckpointError(
            f"{path}: weights do not match config {cfg.name!r} (missing {missing[:3]}, unexpected {extra[:3]})"
        )
    for k, v in want.items():
        if tuple(v.shape) != tuple(tensors[k].shape):
            raise CheckpointError(
                f"{path}: {k} has shape {tuple(tensors[k].shape)}, config {cfg.name!r} needs {tuple(v.shape)}"
            )
        if tensors[k].dtype != v.dtype:
            raise CheckpointError(f"{path}: {k} is {tensors[k].dtype}, the model needs {v.dtype}")
        if not torch.isfinite(tensors[k]).all():
            raise CheckpointError(f"{path}: {k} holds NaN or inf")
    del skeleton
    model = SafePathNet(cfg)
    model.load_state_dict(tensors)
    model.eval()
    return model, meta


def blend_models(
    a: str | os.PathLike, b: str | os.PathLike, weight: float
) -> tuple[SafePathNet, dict]:
    """(1 - weight) * A + weight * B, tensor by tensor: weight-space interpolation of two
    fine-tunes of one model (WiSE-FT, Wortsman et al. 2022), e.g. a DAgger round and the
    model it started from. Both must have the same config and input features; the result
    keeps A's metadata, with `blend` naming both and B's training.
    """
    import math

    if not (math.isfinite(weight) and 0.0 <= weight <= 1.0):
        raise CheckpointError(f"blend weight {weight}: must be a finite number in [0, 1]")
    ma, meta_a = load_model(a)
    mb, meta_b = load_model(b, config=ma.cfg)
    if meta_a.get("features") != meta_b.get("features"):
        fa, fb = meta_a.get("features") or {}, meta_b.get("features") or {}
        diff = ", ".join(k for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k))
        raise CheckpointError(f"{b}: its input features differ from {a}'s ({diff})")
    sb = mb.state_dict()
    mixed = {
        k: (1 - weight) * v + weight * sb[k] if v.is_floating_point() else v
        for k, v in ma.state_dict().items()
    }
    ma.load_state_dict(mixed)
    meta = {k: v for k, v in meta_a.items() if k not in ("config", "optimizer")}
    meta["blend"] = {
        "a": str(a),
        "b": str(b),
        "weight": weight,
        "b_trained_on": meta_b.get("trained_on"),
        "b_train": meta_b.get("train"),
        "b_history": meta_b.get("history"),
    }
    return ma, meta


def provenance(path: str | os.PathLike | None) -> dict[str, str]:
    """What names a checkpoint in a recording or report: its path (`pretrained` for the
    shipped one), the SHA-256 of the file, its model config and what it was trained on."""
    import hashlib

    from core.fileio import open_input

    p = PRETRAINED if path in (None, "pretrained") else Path(path)
    h = hashlib.sha256()
    meta = read_metadata(p)
    with open_input(p, limits.MAX_CHECKPOINT_BYTES, "a checkpoint", CheckpointError) as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {
        "checkpoint": "pretrained" if path in (None, "pretrained") else str(path),
        "sha256": h.hexdigest(),
        "config": str((meta.get("config") or {}).get("name", "?")),
        "epoch": str(meta.get("epoch", "?")),
        "trained_on": str(meta.get("trained_on", "?")),
    }
