"""A policy's export folder in the standard pretrained-model layout, and reading it back.

Layout written by :func:`save_pretrained` (``DiffusionPolicy.save_pretrained``)::

    config.json                         {"config": the run's Config as plain data, "layout",
                                         "parameter_counts", "param_dtype", provenance (epoch,
                                         step, ema, ...)}
    model.safetensors                   every tensor, when they fit one shard of ``shard_mib``
    model-0000i-of-0000N.safetensors    otherwise: shards named the standard way, with
    model.safetensors.index.json        {"metadata": {"total_size"}, "weight_map": {name: file}}

Standard tools read it: ``safetensors.torch.load_file`` on the weight files gives the tensors of
``DiffusionPolicy.state_dict()`` by name and shape, ``json`` reads the config. The shards come
from ``huggingface_hub.split_torch_state_dict_into_shards``: no tensor is split across files (one
larger than a shard gets a shard of its own). Parameters may be stored in bfloat16; buffers
(normalizer and latent statistics) always stay float32 because workspace offsets need the
precision. The folder is written under a temporary name beside its destination and renamed into
place, so a reader never sees half an export; a non-empty folder is replaced only when asked.

The older layout still loads (:func:`load_pretrained`, :func:`load_weights`, :func:`read_meta`,
:func:`read_config` take both): ``config.yaml`` + ``policy.json`` (token layout, counts, dtype,
shard list, provenance) + ``model-*-of-*.safetensors`` in which a tensor larger than a shard was
cut along dim 0 into ``name@@part{i}`` pieces.

A missing, truncated or malformed file of an export is one ``ValueError`` naming it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch

from hpga_fast.config import Config, from_dict
from hpga_fast.policy.tokens import TokenLayout

__all__ = [
    "CONFIG_NAME",
    "WEIGHTS_NAME",
    "INDEX_NAME",
    "is_export_dir",
    "save_pretrained",
    "read_meta",
    "read_config",
    "load_weights",
    "load_pretrained",
]

log = logging.getLogger(__name__)

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
INDEX_NAME = "model.safetensors.index.json"
FORMAT_VERSION = 1
# the older layout's files
_OLD_META, _OLD_CONFIG, _OLD_SEP = "policy.json", "config.yaml", "@@part"
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
# keys of config.json that save_pretrained fills itself (``extra`` may not replace them)
_OWN_KEYS = ("format_version", "config", "layout", "parameter_counts", "param_dtype")


def is_export_dir(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds an export (``config.json``, or an older layout's ``policy.json``)."""
    p = Path(path)
    return (p / CONFIG_NAME).is_file() or (p / _OLD_META).is_file()


# ------------------------------------------------------------------------------ writing
def save_pretrained(
    policy: torch.nn.Module,
    save_directory: str | os.PathLike,
    *,
    shard_mib: float = 16.0,
    dtype: str | torch.dtype = "float32",
    extra: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``policy`` (a :class:`~hpga_fast.policy.policy.DiffusionPolicy`) as an export folder.

    Parameters
    ----------
    policy : DiffusionPolicy
        Usually the trainer's EMA copy; its ``cfg``, ``layout`` and ``state_dict()`` are written.
    save_directory : path
        The export folder (its parent is created).
    shard_mib : float
        Largest weight file in MiB (a safetensors header margin included); the state dict is one
        ``model.safetensors`` when it fits, else standard shards plus the index.
    dtype : "float32" | "bfloat16" (or the torch dtype)
        Storage dtype of floating-point parameters; buffers stay float32.
    extra : dict, optional
        Provenance merged into ``config.json`` (``epoch``, ``step``, ``ema``, ...).
    overwrite : bool
        Replace an existing non-empty ``save_directory`` (else ``FileExistsError``).

    Returns
    -------
    Path of the export folder.
    """
    from huggingface_hub import split_torch_state_dict_into_shards
    from safetensors.torch import save_file

    dt = _DTYPES.get(dtype) if isinstance(dtype, str) else dtype
    if dt not in _DTYPES.values():
        raise ValueError(f"export dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    if not shard_mib > 0:
        raise ValueError(f"shard_mib must be > 0, got {shard_mib!r}")
    clash = sorted(set(extra or {}) & set(_OWN_KEYS))
    if clash:
        raise ValueError(f"extra keys {clash} are written by save_pretrained itself")
    out = Path(save_directory)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"export path {str(out)!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"export folder {str(out)!r} is not empty (pass overwrite=True)")

    state = _storage_state(policy, dt)
    max_bytes = int(shard_mib * 2**20)
    # safetensors adds a JSON header per file: keep a margin so that the *file* fits
    budget = max(max_bytes - 256 * 1024, max_bytes // 2)
    split = split_torch_state_dict_into_shards(state, max_shard_size=budget)
    meta = {
        "format_version": FORMAT_VERSION,
        "config": policy.cfg.to_dict(),
        "layout": dataclasses.asdict(policy.layout),
        "parameter_counts": policy.parameter_counts(),
        "param_dtype": str(dt).replace("torch.", ""),
        **(extra or {}),
    }
    target = Path(os.path.abspath(out))  # a name for the siblings also when out is "."
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex[:12]}")
    tmp.mkdir()
    try:
        for fname, names in split.filename_to_tensors.items():
            save_file({n: state[n] for n in names}, str(tmp / fname), metadata={"format": "pt"})
        if split.is_sharded:
            index = {"metadata": split.metadata, "weight_map": split.tensor_to_filename}
            (tmp / INDEX_NAME).write_text(json.dumps(index, indent=2) + "\n")
        (tmp / CONFIG_NAME).write_text(json.dumps(meta, indent=2) + "\n")
        _move_into_place(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    n = len(split.filename_to_tensors)
    log.info("exported %d weight file(s) to %s", n, out)
    return out


def _storage_state(policy: torch.nn.Module, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """The state dict on the CPU as stored: own memory per tensor (safetensors refuses shared
    storage), floating parameters in ``dtype``, buffers as they are (float32)."""
    params = {n for n, _ in policy.named_parameters()}
    out = {}
    for name, t in policy.state_dict().items():
        t = t.detach().to("cpu")
        if name in params and t.is_floating_point():
            t = t.to(dtype)
        out[name] = t.contiguous().clone()
    return out


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` folder to ``out``; a non-empty ``out`` is moved aside first
    (a directory cannot be renamed onto a non-empty one) and deleted afterwards."""
    if not (out.is_dir() and any(out.iterdir())):
        os.replace(tmp, out)  # onto a missing or empty folder
        return
    old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:12]}")
    os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(old, out)  # the previous export stays where it was
        raise
    shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------------ reading
def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"export file {str(path)!r} is unreadable or truncated ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"export file {str(path)!r} must hold a JSON object")
    return data


def read_meta(export_dir: str | os.PathLike) -> dict:
    """``config.json`` of an export (older layout: ``policy.json``) as a dict: the token
    ``layout``, ``parameter_counts``, ``param_dtype`` and the provenance (``epoch``, ...)."""
    d = Path(export_dir)
    if (d / CONFIG_NAME).is_file():
        return _read_json(d / CONFIG_NAME)
    if (d / _OLD_META).is_file():
        return _read_json(d / _OLD_META)
    raise ValueError(f"export {str(d)!r}: no {CONFIG_NAME} (nor an older {_OLD_META})")


def read_config(export_dir: str | os.PathLike, meta: dict | None = None) -> Config:
    """The run's validated :class:`Config` of an export (``config.json``, or an older
    ``config.yaml``)."""
    d = Path(export_dir)
    meta = read_meta(d) if meta is None else meta
    if (d / CONFIG_NAME).is_file():
        path = d / CONFIG_NAME
        if not isinstance(meta.get("config"), dict):
            raise ValueError(f"export file {str(path)!r} lacks the run's 'config'")
        try:
            return from_dict(meta["config"])
        except ValueError as e:
            raise ValueError(f"export file {str(path)!r} holds an invalid config ({e})") from None
    import yaml

    path = d / _OLD_CONFIG
    try:
        return from_dict(yaml.safe_load(path.read_text()))
    except FileNotFoundError:
        raise ValueError(f"export {str(d)!r}: no {_OLD_CONFIG}") from None
    except (OSError, yaml.YAMLError, ValueError, TypeError) as e:
        raise ValueError(f"export file {str(path)!r} is unreadable or invalid ({e})") from None


def _load_file(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as e:  # noqa: BLE001 - safetensors' own error types vary by version
        raise ValueError(
            f"export shard {str(path)!r} is unreadable or truncated ({type(e).__name__}: {e})"
        ) from None


def _weight_files(d: Path) -> tuple[list[Path], set[str] | None]:
    """This layout's weight files, and the tensor names the index promises (None: unsharded)."""
    index_path = d / INDEX_NAME
    if index_path.is_file():
        weight_map = _read_json(index_path).get("weight_map")
        if not isinstance(weight_map, dict) or not weight_map:
            raise ValueError(f"export file {str(index_path)!r} lacks its 'weight_map'")
        files = []
        for f in dict.fromkeys(weight_map.values()):
            if not isinstance(f, str) or not (d / f).is_file():
                raise ValueError(
                    f"export {str(d)!r}: shard {f!r} listed in {INDEX_NAME} is missing"
                )
            files.append(d / f)
        return files, set(weight_map)
    if (d / WEIGHTS_NAME).is_file():
        return [d / WEIGHTS_NAME], None
    raise ValueError(f"export {str(d)!r}: no {WEIGHTS_NAME} (nor {INDEX_NAME})")


def _load_old_weights(d: Path, meta: dict) -> dict[str, torch.Tensor]:
    """The older layout: the shards policy.json lists, ``name@@part{i}`` pieces joined."""
    if not isinstance(meta.get("shards"), list):
        raise ValueError(f"export file {str(d / _OLD_META)!r} lacks its list of 'shards'")
    raw: dict[str, torch.Tensor] = {}
    for f in meta["shards"]:
        if not (d / f).is_file():
            raise ValueError(f"export {str(d)!r}: shard {f!r} listed in {_OLD_META} is missing")
        raw.update(_load_file(d / f))
    parts: dict[str, dict[int, torch.Tensor]] = {}
    out: dict[str, torch.Tensor] = {}
    for k, v in raw.items():
        if _OLD_SEP in k:
            base, idx = k.split(_OLD_SEP)
            parts.setdefault(base, {})[int(idx)] = v
        else:
            out[k] = v
    shapes = meta.get("shapes", {})
    for base, ps in parts.items():
        t = torch.cat([ps[i] for i in range(len(ps))], dim=0)
        out[base] = t.reshape(shapes[base]) if base in shapes else t
    return out


def load_weights(
    export_dir: str | os.PathLike, dtype: torch.dtype | None = torch.float32
) -> dict[str, torch.Tensor]:
    """The state dict of an export folder (either layout), floating tensors cast to ``dtype``
    (None keeps the stored dtype)."""
    d = Path(export_dir)
    meta = read_meta(d)
    if (d / CONFIG_NAME).is_file():
        files, promised = _weight_files(d)
        out: dict[str, torch.Tensor] = {}
        for f in files:
            out.update(_load_file(f))
        if promised is not None and set(out) != promised:
            missing = sorted(promised - set(out))[:3]
            raise ValueError(
                f"export {str(d)!r}: the shards do not hold the tensors {INDEX_NAME} lists "
                f"(e.g. missing {missing})"
            )
    else:
        out = _load_old_weights(d, meta)
    if dtype is not None:
        out = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in out.items()}
    return out


def load_pretrained(cls: type, export_dir: str | os.PathLike, device: str | torch.device = "cpu"):
    """Rebuild ``cls`` (:class:`~hpga_fast.policy.policy.DiffusionPolicy`) from an export folder
    of either layout, in float32 and eval mode, on ``device``."""
    d = Path(export_dir)
    meta = read_meta(d)
    cfg = read_config(d, meta)
    meta_file = d / (CONFIG_NAME if (d / CONFIG_NAME).is_file() else _OLD_META)
    try:
        layout = TokenLayout(**meta["layout"])
    except (KeyError, TypeError) as e:
        raise ValueError(
            f"export file {str(meta_file)!r} lacks a valid token 'layout' ({e})"
        ) from None
    state = load_weights(d)
    if cfg.diffusion.latent_norm and cfg.network in ("hpga_u", "hpga_t"):
        if "latent.offset" not in state:
            # exported before the diffused latent had its own scale: it was diffused unscaled
            log.info("%s has no latent scale (an older export): diffusing unscaled", d)
            cfg.diffusion.latent_norm = False
    policy = cls(cfg, layout)
    try:
        policy.load_state_dict(state)
    except RuntimeError as e:  # missing/unexpected keys or shapes: not this config's weights
        why = " ".join(str(e).split())[:300]
        raise ValueError(f"export {str(d)!r}: weights do not fit its config ({why})") from None
    return policy.to(device).eval()
