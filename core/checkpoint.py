"""Checkpoints: weights as safetensors, the config as JSON (inside the file's metadata and
beside it). Nothing is ever unpickled: a pickle or torch.save file is refused."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from core.errors import CheckpointError
from core.fileio import atomic_path
from core.model import ModelConfig, SafePathNet

WEIGHTS_DIR = Path(__file__).parent / "weights"
PRETRAINED = WEIGHTS_DIR / "spn_small.safetensors"


def _atomic(path: Path, write) -> None:
    with atomic_path(path) as tmp:
        write(str(tmp))


def save_checkpoint(path: str | os.PathLike, model: SafePathNet, info: dict | None = None) -> Path:
    """Write `model` to `path` (.safetensors) and `path` with .json: config plus `info`."""
    path = Path(path)
    meta = {"config": model.cfg.to_dict(), **(info or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    _atomic(path, lambda p: save_file(tensors, p, metadata={"spn_viz": json.dumps(meta)}))
    _atomic(
        path.with_suffix(".json"), lambda p: Path(p).write_text(json.dumps(meta, indent=2) + "\n")
    )
    return path


def _sniff(path: Path) -> None:
    """Refuse anything that is not a safetensors file, naming pickles for what they are."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(9)
    if len(head) == 9:
        (n,) = struct.unpack("<Q", head[:8])
        if 0 < n <= size - 8 and head[8:9] == b"{":
            return
    if (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")) or head[
        :4
    ] == b"PK\x03\x04":
        raise CheckpointError(
            f"{path}: is a pickle / torch.save file; spn-viz loads safetensors only"
        )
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


def load_model(
    path: str | os.PathLike, config: ModelConfig | None = None
) -> tuple[SafePathNet, dict]:
    """The model stored at `path` (in eval mode) and its metadata.

    config: if given, the checkpoint's config must equal it.
    """
    tensors, meta = read_checkpoint(path)
    try:
        cfg = ModelConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad config in metadata ({e})") from e
    if config is not None and config != cfg:
        raise CheckpointError(
            f"{path}: config {cfg.name!r} does not match the requested {config.name!r}"
        )
    model = SafePathNet(cfg)
    want = model.state_dict()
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
        if not torch.isfinite(tensors[k]).all():
            raise CheckpointError(f"{path}: {k} holds NaN or inf")
    model.load_state_dict(tensors)
    model.eval()
    return model, meta
