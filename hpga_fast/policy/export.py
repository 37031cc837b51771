"""EMA weight export as sharded safetensors, and loading a policy back from it.

Layout of an export folder::

    config.yaml                         the run's Config (plain data)
    policy.json                         token layout, parameter counts, dtype, shard list
    model-00001-of-0000N.safetensors    shards, each at most ``shard_mib`` MiB

Tensors larger than a shard are split along dim 0 into ``name@@part{i}`` pieces and joined on
load (weights travel back from the GPU host in files of at most 16 MiB). Parameters may be stored
in bfloat16; buffers (normalizer statistics) always stay float32 because workspace offsets need
the precision.

A missing, truncated or malformed file of an export is one ``ValueError`` naming it.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import torch

from hpga_fast.atomic import atomic_path, atomic_write

__all__ = ["save_ema_safetensors", "load_ema_safetensors", "load_policy"]

log = logging.getLogger(__name__)
_SEP = "@@part"


def _split(name: str, t: torch.Tensor, max_bytes: int) -> list[tuple[str, torch.Tensor]]:
    nbytes = t.numel() * t.element_size()
    if nbytes <= max_bytes or t.dim() == 0 or t.shape[0] <= 1:
        if nbytes > max_bytes:
            # a single row over the limit: flatten first so that it can still be cut
            t = t.reshape(-1)
        else:
            return [(name, t)]
    row_bytes = nbytes // t.shape[0]
    rows = max(1, max_bytes // max(row_bytes, 1))
    n = math.ceil(t.shape[0] / rows)
    return [(f"{name}{_SEP}{i}", t[i * rows : (i + 1) * rows]) for i in range(n)]


def save_ema_safetensors(
    model: torch.nn.Module,
    out_dir: str | os.PathLike,
    shard_mib: float = 16.0,
    dtype: str | torch.dtype = "float32",
    config_yaml: str | None = None,
    extra: dict | None = None,
) -> list[Path]:
    """Write ``model``'s state dict as safetensors shards of at most ``shard_mib`` MiB.

    Parameters
    ----------
    model : nn.Module
        Usually the EMA copy of a :class:`~hpga_fast.policy.policy.DiffusionPolicy`.
    out_dir : path (created; files are written to a temp name and renamed).
    shard_mib : float
    dtype : "float32" | "bfloat16" (or a torch dtype) for floating-point parameters.
    config_yaml : str, optional — written to ``config.yaml``.
    extra : dict, optional — merged into ``policy.json``.

    Returns
    -------
    list of shard paths.
    """
    from safetensors.torch import save_file

    if isinstance(dtype, str):
        dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    max_bytes = int(shard_mib * 1024 * 1024)
    # safetensors adds a JSON header per file; keep a margin so that the *file* fits.
    budget = max(max_bytes - 256 * 1024, max_bytes // 2)
    param_names = {n for n, _ in model.named_parameters()}
    pieces: list[tuple[str, torch.Tensor]] = []
    shapes: dict[str, list[int]] = {}
    for name, t in model.state_dict().items():
        t = t.detach().to("cpu")
        if name in param_names and t.is_floating_point():
            t = t.to(dtype)
        split = _split(name, t.contiguous(), budget)
        if len(split) > 1:
            shapes[name] = list(t.shape)
        pieces.extend(split)
    shards: list[dict[str, torch.Tensor]] = [{}]
    sizes = [0]
    for name, t in pieces:
        nb = t.numel() * t.element_size()
        if sizes[-1] + nb > budget and shards[-1]:
            shards.append({})
            sizes.append(0)
        shards[-1][name] = t.clone()
        sizes[-1] += nb
    files = []
    n = len(shards)
    for i, sd in enumerate(shards):
        path = out / f"model-{i + 1:05d}-of-{n:05d}.safetensors"
        with atomic_path(path) as tmp:
            save_file(sd, str(tmp), metadata={"format": "pt"})
        files.append(path)
    # Remove shards of an older export with a different shard count.
    for old in out.glob("model-*-of-*.safetensors"):
        if old not in files:
            old.unlink()
    meta = {
        "shards": [f.name for f in files],
        "param_dtype": str(dtype).replace("torch.", ""),
        "shapes": shapes,
    }
    meta.update(extra or {})
    atomic_write(out / "policy.json", json.dumps(meta, indent=2))
    if config_yaml is not None:
        atomic_write(out / "config.yaml", config_yaml)
    log.info("exported %d shard(s) to %s (max %.1f MiB each)", n, out, max(sizes) / 2**20)
    return files


def _read_meta(d: Path) -> dict:
    path = d / "policy.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"export {str(d)!r}: no policy.json") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"export file {str(path)!r} is unreadable or truncated ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("shards"), list):
        raise ValueError(f"export file {str(path)!r} lacks its list of 'shards'")
    return meta


def load_ema_safetensors(
    export_dir: str | os.PathLike, dtype: torch.dtype | None = torch.float32
) -> dict[str, torch.Tensor]:
    """Read the shards of an export folder back into one state dict (split tensors joined).

    ``dtype`` casts floating tensors (None keeps the stored dtype). A missing or truncated
    file raises ``ValueError`` naming it.
    """
    from safetensors.torch import load_file

    d = Path(export_dir)
    meta = _read_meta(d)
    raw: dict[str, torch.Tensor] = {}
    for f in meta["shards"]:
        path = d / f
        if not path.is_file():
            raise ValueError(f"export {str(d)!r}: shard {f!r} listed in policy.json is missing")
        try:
            raw.update(load_file(str(path)))
        except Exception as e:  # noqa: BLE001 - safetensors' own error types vary by version
            raise ValueError(
                f"export shard {str(path)!r} is unreadable or truncated ({type(e).__name__}: {e})"
            ) from None
    parts: dict[str, dict[int, torch.Tensor]] = {}
    out: dict[str, torch.Tensor] = {}
    for k, v in raw.items():
        if _SEP in k:
            base, idx = k.split(_SEP)
            parts.setdefault(base, {})[int(idx)] = v
        else:
            out[k] = v
    shapes = meta.get("shapes", {})
    for base, ps in parts.items():
        t = torch.cat([ps[i] for i in range(len(ps))], dim=0)
        if base in shapes:
            t = t.reshape(shapes[base])
        out[base] = t
    if dtype is not None:
        out = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in out.items()}
    return out


def load_policy(export_dir: str | os.PathLike, device: str | torch.device = "cpu"):
    """Rebuild the :class:`DiffusionPolicy` of an export folder with its EMA weights (eval mode)."""
    import yaml

    from hpga_fast.config import from_dict
    from hpga_fast.policy.policy import DiffusionPolicy
    from hpga_fast.policy.tokens import TokenLayout

    d = Path(export_dir)
    cfg_path = d / "config.yaml"
    try:
        cfg = from_dict(yaml.safe_load(cfg_path.read_text()))
    except FileNotFoundError:
        raise ValueError(f"export {str(d)!r}: no config.yaml") from None
    except (OSError, yaml.YAMLError, ValueError) as e:
        raise ValueError(f"export file {str(cfg_path)!r} is unreadable or invalid ({e})") from None
    meta = _read_meta(d)
    if not isinstance(meta.get("layout"), dict):
        raise ValueError(f"export file {str(d / 'policy.json')!r} lacks the token 'layout'")
    layout = TokenLayout(**meta["layout"])
    state = load_ema_safetensors(d)
    if cfg.diffusion.latent_norm and cfg.network in ("hpga_u", "hpga_t"):
        if "latent.offset" not in state:
            # exported before the diffused latent had its own scale: it was diffused unscaled
            log.info("%s has no latent scale (an older export): diffusing unscaled", d)
            cfg.diffusion.latent_norm = False
    policy = DiffusionPolicy(cfg, layout)
    try:
        policy.load_state_dict(state)
    except RuntimeError as e:  # missing/unexpected keys or shapes: not this config's weights
        why = " ".join(str(e).split())[:300]
        raise ValueError(f"export {str(d)!r}: weights do not fit its config.yaml ({why})") from None
    return policy.to(device).eval()
