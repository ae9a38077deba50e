"""Checkpoints as safetensors: tensors plus JSON metadata, written atomically, no pickle.

Module state dicts are stored under a prefix; optimiser states are flattened to one tensor
per (parameter, slot) with their hyper-parameters in the metadata, so loading never
unpickles anything.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not fit the model it is loaded into."""


def optimizer_tensors(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict, dict]:
    """(tensors, metadata) of an optimiser state."""
    sd = opt.state_dict()
    tensors = {}
    for pid, slots in sd["state"].items():
        for k, v in slots.items():
            t = v if torch.is_tensor(v) else torch.tensor(v)
            tensors[f"{prefix}/state/{pid}/{k}"] = t.detach().clone().contiguous()
    return tensors, {"param_groups": sd["param_groups"]}


def load_optimizer(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict, prefix: str
) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    head = f"{prefix}/state/"
    for key, t in tensors.items():
        if key.startswith(head):
            pid, slot = key[len(head) :].split("/", 1)
            state.setdefault(int(pid), {})[slot] = t
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def module_optimizers(module: torch.nn.Module) -> dict[str, torch.optim.Optimizer]:
    """Every `optimizer` attribute of a module and its sub-modules, by module path."""
    out = {}
    for name, sub in module.named_modules():
        opt = getattr(sub, "optimizer", None)
        if isinstance(opt, torch.optim.Optimizer):
            out[name or "."] = opt
    return out


def state_tensors(module: torch.nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {
        f"{prefix}/{k}": v.detach().clone().contiguous() for k, v in module.state_dict().items()
    }


def load_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str) -> None:
    head = f"{prefix}/"
    sd = {k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)}
    own = module.state_dict()
    missing = sorted(set(own) - set(sd))
    if missing:
        raise CheckpointError(f"checkpoint lacks {prefix} entries: {', '.join(missing[:5])}")
    for k, v in own.items():
        if sd[k].shape != v.shape:
            raise CheckpointError(
                f"{prefix}/{k} has shape {tuple(sd[k].shape)} in the checkpoint but "
                f"{tuple(v.shape)} here (different task, method or network size?)"
            )
    module.load_state_dict(sd, strict=False)


def save_checkpoint(path: Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    """Write atomically: a temporary file in the same folder, then one rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={"meta": json.dumps(meta)})
        # After writing: mkstemp makes the file private, and safetensors keeps that mode.
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(tensors, metadata) or a CheckpointError saying what is wrong with the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        tensors = load_file(path)
        from safetensors import safe_open

        with safe_open(path, framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("meta", "{}"))
    except (SafetensorError, OSError, ValueError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupt or not a safetensors file: {e}") from e
    return tensors, meta
