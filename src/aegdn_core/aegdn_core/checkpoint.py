"""Safe AE-GDN checkpoints: a state dict plus the config that rebuilds the network, never a pickle.

The native format is a ``safetensors`` file whose string metadata holds::

    format          "aegdn-checkpoint"
    format_version  "1"
    architecture    "AE-GDN"
    model_config    JSON of ``ModelConfig.to_dict()``
    ...             any extra caller metadata (string to string)

For training scripts that write ``torch.save`` files, ``load_checkpoint`` also reads a ``.pt``/``.pth``
file holding ``{"model_config": dict, "state_dict": {name: Tensor}}`` (optionally
``"metadata": {str: str}``). It is unpickled only with ``torch.load(..., weights_only=True)``,
which refuses to call arbitrary code. The format is recognised from the file's first bytes, not
its name.

Every failure is raised as ``CheckpointError``.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor

from aegdn_core.errors import CheckpointError
from aegdn_core.model import AEGDN, ARCHITECTURE_NAME, ModelConfig, build_model

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "LoadedCheckpoint",
    "load_checkpoint",
    "save_checkpoint",
]

_LOGGER = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "aegdn-checkpoint"
CHECKPOINT_FORMAT_VERSION = "1"

_FORMAT_KEY = "format"
_VERSION_KEY = "format_version"
_ARCHITECTURE_KEY = "architecture"
_CONFIG_KEY = "model_config"
_RESERVED_KEYS = frozenset({_FORMAT_KEY, _VERSION_KEY, _ARCHITECTURE_KEY, _CONFIG_KEY})

_TORCH_STATE_DICT_KEY = "state_dict"
_TORCH_METADATA_KEY = "metadata"
# torch.save writes a zip archive (current) or a raw pickle starting with the PROTO opcode (legacy).
_ZIP_MAGIC = b"PK\x03\x04"
_PICKLE_PROTO_OPCODE = b"\x80"


class LoadedCheckpoint(NamedTuple):
    """A network rebuilt from a checkpoint (in eval mode), its config and the caller's metadata."""

    model: AEGDN
    config: ModelConfig
    metadata: dict[str, str]


def save_checkpoint(
    path: str | os.PathLike[str],
    model: AEGDN,
    config: ModelConfig,
    metadata: Mapping[str, str] | None = None,
) -> None:
    """Write ``model``'s state dict and ``config`` to a safetensors file at ``path``.

    ``metadata`` is extra string-to-string information (epoch, dataset, ...) returned by
    ``load_checkpoint``; it may not use the reserved keys. The file is written to a temporary
    name and then moved into place, so a crash never leaves a half-written checkpoint.
    """
    if model.config != config:
        raise CheckpointError(
            f"config {config} does not describe the model, which was built from {model.config}"
        )
    extra = dict(metadata or {})
    clashes = sorted(_RESERVED_KEYS.intersection(extra))
    if clashes:
        raise CheckpointError(
            f"metadata keys {clashes} are reserved by the checkpoint format"
        )
    not_strings = sorted(
        key
        for key, value in extra.items()
        if not (isinstance(key, str) and isinstance(value, str))
    )
    if not_strings:
        raise CheckpointError(
            f"metadata must map strings to strings; bad entries: {not_strings}"
        )

    header = {
        _FORMAT_KEY: CHECKPOINT_FORMAT,
        _VERSION_KEY: CHECKPOINT_FORMAT_VERSION,
        _ARCHITECTURE_KEY: ARCHITECTURE_NAME,
        _CONFIG_KEY: json.dumps(config.to_dict(), sort_keys=True),
        **extra,
    }
    tensors = {
        name: tensor.detach().to("cpu").contiguous()
        for name, tensor in model.state_dict().items()
    }
    target = Path(path)
    partial = target.with_name(target.name + ".partial")
    try:
        save_file(tensors, partial, metadata=header)
        partial.replace(target)
    except (OSError, SafetensorError) as err:
        partial.unlink(missing_ok=True)
        raise CheckpointError(f"cannot write checkpoint {target}: {err}") from err
    _LOGGER.debug("saved %s checkpoint %s", ARCHITECTURE_NAME, target)


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> LoadedCheckpoint:
    """Rebuild the network stored at ``path`` through ``build_model`` and load it strictly.

    Reads the native safetensors format, or a ``torch.save`` dict (weights-only unpickling).
    The returned model is on ``device`` and in eval mode.
    """
    source = Path(path)
    if not source.is_file():
        raise CheckpointError(f"checkpoint {source} does not exist or is not a file")
    try:
        with source.open("rb") as stream:
            head = stream.read(len(_ZIP_MAGIC))
    except OSError as err:
        raise CheckpointError(f"cannot read checkpoint {source}: {err}") from err

    if head.startswith((_ZIP_MAGIC, _PICKLE_PROTO_OPCODE)):
        config, state_dict, metadata = _read_torch_file(source)
    else:
        config, state_dict, metadata = _read_safetensors_file(source)

    model = build_model(config)
    _load_state_dict_strictly(model, state_dict, source)
    model.to(device)
    model.eval()
    return LoadedCheckpoint(model=model, config=config, metadata=metadata)


def _read_safetensors_file(
    source: Path,
) -> tuple[ModelConfig, dict[str, Tensor], dict[str, str]]:
    try:
        with safe_open(source, framework="pt", device="cpu") as handle:
            header = handle.metadata() or {}
            state_dict = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (OSError, SafetensorError) as err:
        raise CheckpointError(
            f"{source} is not a readable safetensors checkpoint: {err}"
        ) from err

    if header.get(_FORMAT_KEY) != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{source} has format tag {header.get(_FORMAT_KEY)!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    if header.get(_VERSION_KEY) != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{source} has format version {header.get(_VERSION_KEY)!r}, "
            f"this reader supports {CHECKPOINT_FORMAT_VERSION!r}"
        )
    if header.get(_ARCHITECTURE_KEY) != ARCHITECTURE_NAME:
        raise CheckpointError(
            f"{source} holds architecture {header.get(_ARCHITECTURE_KEY)!r}, "
            f"expected {ARCHITECTURE_NAME!r}"
        )
    try:
        config_data = json.loads(header.get(_CONFIG_KEY, ""))
    except json.JSONDecodeError as err:
        raise CheckpointError(
            f"{source} has no valid JSON model config: {err}"
        ) from err
    config = _parse_config(config_data, source)
    metadata = {
        key: value for key, value in header.items() if key not in _RESERVED_KEYS
    }
    return config, state_dict, metadata


def _read_torch_file(
    source: Path,
) -> tuple[ModelConfig, dict[str, Tensor], dict[str, str]]:
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as err:
        raise CheckpointError(
            f"{source} could not be loaded as a weights-only torch file (pickled code or objects "
            f"are refused): {err}"
        ) from err

    if not isinstance(payload, Mapping) or not {
        _CONFIG_KEY,
        _TORCH_STATE_DICT_KEY,
    } <= set(payload):
        raise CheckpointError(
            f"{source} must hold a dict with keys {_CONFIG_KEY!r} and {_TORCH_STATE_DICT_KEY!r}"
        )
    state_dict = payload[_TORCH_STATE_DICT_KEY]
    if not isinstance(state_dict, Mapping) or not all(
        isinstance(name, str) and isinstance(tensor, Tensor)
        for name, tensor in state_dict.items()
    ):
        raise CheckpointError(
            f"{source}: {_TORCH_STATE_DICT_KEY!r} must map names to tensors"
        )
    metadata = payload.get(_TORCH_METADATA_KEY, {})
    if not isinstance(metadata, Mapping) or not all(
        isinstance(key, str) and isinstance(value, str)
        for key, value in metadata.items()
    ):
        raise CheckpointError(
            f"{source}: {_TORCH_METADATA_KEY!r} must map strings to strings"
        )
    config = _parse_config(payload[_CONFIG_KEY], source)
    return config, dict(state_dict), dict(metadata)


def _parse_config(data: Any, source: Path) -> ModelConfig:
    if not isinstance(data, Mapping):
        raise CheckpointError(
            f"{source}: the model config must be a mapping, got {type(data).__name__}"
        )
    try:
        return ModelConfig.from_dict(data)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{source} has an invalid model config: {err}") from err


def _load_state_dict_strictly(
    model: AEGDN, state_dict: Mapping[str, Tensor], source: Path
) -> None:
    expected = set(model.state_dict())
    given = set(state_dict)
    if expected != given:
        missing = sorted(expected - given)
        unexpected = sorted(given - expected)
        raise CheckpointError(
            f"{source} does not fit {model.config}: missing keys {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''} ({len(missing)}), unexpected keys "
            f"{unexpected[:5]}{' ...' if len(unexpected) > 5 else ''} ({len(unexpected)})"
        )
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as err:
        # Same names, different shapes or dtypes that cannot be copied.
        raise CheckpointError(f"{source} does not fit {model.config}: {err}") from err
