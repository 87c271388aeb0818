"""Fingerprints of frozen encoders: what a latent cache and a critic checkpoint compare."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import torch
from torch import Tensor


def tensors_fingerprint(tensors: dict[str, Tensor], extra: Any) -> str:
    """SHA-256 of `extra` (as JSON) and of every tensor's name, dtype, shape and bytes.

    Two encoders with the same fingerprint give the same features whatever their names or paths;
    any changed weight or setting gives another fingerprint.
    """
    digest = hashlib.sha256(json.dumps(extra, sort_keys=True, default=str).encode())
    for name, tensor in sorted(tensors.items()):
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{t.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(t.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()
