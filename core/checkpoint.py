"""Checkpoints: weights as safetensors, the config as JSON (inside the file's metadata and
beside it). Nothing is ever unpickled: a pickle or torch.save file is refused."""

from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from core.errors import CheckpointError
from core.model import ModelConfig, SafePathNet

WEIGHTS_DIR = Path(__file__).parent / "weights"
PRETRAINED = WEIGHTS_DIR / "spn_small.safetensors"


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path: str | os.PathLike, model: SafePathNet, info: dict | None = None) -> Path:
    """Write `model` to `path` (.safetensors) and `path` with .json: config plus `info`."""
    path = Path(path)
    meta = {"config": model.cfg.to_dict(), **(info or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    _atomic(path, lambda p: save_file(tensors, p, metadata={"spn_viz": json.dumps(meta)}))
    _atomic(path.with_suffix(".json"), lambda p: Path(p).write_text(json.dumps(meta, indent=2) + "\n"))
    return path


def _sniff(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:1] == b"\x80" or head[:2] == b"PK":
        raise CheckpointError(f"{path}: is a pickle / torch.save file; spn-viz loads safetensors only")
    if len(head) < 8:
        raise CheckpointError(f"{path}: too short to be a safetensors file")
    (n,) = struct.unpack("<Q", head[:8])
    if n > 100_000_000 or head[8:9] != b"{":
        raise CheckpointError(f"{path}: not a safetensors file (bad header)")


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, metadata) of a checkpoint, validated but not yet put into a model."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    _sniff(path)
    try:
        tensors = load_file(str(path))
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            meta_s = (f.metadata() or {}).get("spn_viz")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: corrupt safetensors file ({e})") from e
    if meta_s is None:
        raise CheckpointError(f"{path}: no spn_viz metadata (not an spn-viz checkpoint)")
    try:
        meta = json.loads(meta_s)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: unreadable spn_viz metadata ({e})") from e
    return tensors, meta


def load_model(path: str | os.PathLike, config: ModelConfig | None = None) -> tuple[SafePathNet, dict]:
    """The model stored at `path` (in eval mode) and its metadata.

    config: if given, the checkpoint's config must equal it.
    """
    tensors, meta = read_checkpoint(path)
    try:
        cfg = ModelConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad config in metadata ({e})") from e
    if config is not None and config != cfg:
        raise CheckpointError(f"{path}: config {cfg.name!r} does not match the requested {config.name!r}")
    model = SafePathNet(cfg)
    want = model.state_dict()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise CheckpointError(f"{path}: weights do not match config {cfg.name!r} (missing {missing[:3]}, unexpected {extra[:3]})")
    for k, v in want.items():
        if tuple(v.shape) != tuple(tensors[k].shape):
            raise CheckpointError(f"{path}: {k} has shape {tuple(tensors[k].shape)}, config {cfg.name!r} needs {tuple(v.shape)}")
        if not torch.isfinite(tensors[k]).all():
            raise CheckpointError(f"{path}: {k} holds NaN or inf")
    model.load_state_dict(tensors)
    model.eval()
    return model, meta
