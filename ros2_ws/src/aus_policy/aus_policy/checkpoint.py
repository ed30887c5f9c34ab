"""Checkpoints: one versioned file holding a learned policy's config, weights, meta-path
list and metric version (`save_checkpoint`, `load_checkpoint`).

File layout (format "aus-checkpoint", version 2): a safetensors file, so any safetensors
reader opens it, and no pickle anywhere (loading never runs code from the file):

    8 bytes      N, the safetensors header length, unsigned little-endian
    N bytes      the safetensors header, JSON: the tensor index (dtype, shape, offsets) and
                 `__metadata__` with two strings:
                     "aus-checkpoint"         this module's header, JSON (the fields below)
                     "aus-checkpoint-sha256"  the SHA-256 of that JSON text
    the rest     the tensor bytes (safetensors' layout, little-endian)

Tensors are named "<state dict name>/<key>" ("model/paths.0.weight"). Header fields:

    format, version       "aus-checkpoint", 2
    kind                  what the weights are for: "student", "teacher", "cgppo", ...
    config                the model's config (a dataclass's asdict), JSON
    metapaths             [{"name": "P1", "sequences": [["S", "D", "I", "T", "S"], ...]}, ...]
    metric_version        aus_sim.metrics.METRIC_VERSION at save time
    torch_version, created (UTC ISO 8601), extra (free JSON)
    weights               {"sha256": of the tensors' bytes in the order below, "nbytes",
                           "tensors": {state dict name: [its keys, in state dict order]}}

Version 1 files (the 48-byte prefix b"AUSCKPT\\n", header length and header SHA-256, the
same JSON header with a per-tensor index and a byte order, then raw 64-byte aligned tensor
bytes) still load; they are never written.

A loaded file must match this build: a version it reads, the same meta-path names and
type sequences (descriptions may differ), the same metric version. JSON turns tuples into
lists. `check_checkpoint` makes every check but the weights' checksum and shapes from the
file's first bytes, its header and its size alone, without importing torch: a command
checks the checkpoints it is given with it before loading anything (torch and the weights
take seconds).
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import os
import struct
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from aus_sim.metapaths import METAPATHS
from aus_sim.metrics import METRIC_VERSION
from aus_sim.outputs import atomic_write

if TYPE_CHECKING:  # torch is imported where tensors are made: check_checkpoint needs none
    import torch

CHECKPOINT_FORMAT = "aus-checkpoint"
CHECKPOINT_VERSION = 2  # written; version 1 is read too
HEADER_KEY = CHECKPOINT_FORMAT  # the safetensors metadata entry holding the header
HEADER_SHA_KEY = f"{CHECKPOINT_FORMAT}-sha256"
DEFAULT_STATE = "model"  # the name a single state dict is stored under
_LENGTH = struct.Struct("<Q")  # safetensors' header length
_MAX_HEADER = 100 * 2**20  # safetensors' own limit on its header
V1_MAGIC = b"AUSCKPT\n"
_V1_PREFIX = struct.Struct("<8sQ32s")  # version 1: magic, header length, header SHA-256


@functools.cache
def _dtypes() -> dict:
    """{name: torch dtype} of the tensors a version 1 checkpoint may hold (torch is imported on first use)."""
    import torch

    return {
        str(d).removeprefix("torch."): d
        for d in (
            torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.complex64, torch.complex128,
            torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool,
        )
    }  # fmt: skip


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: the message names the file and what is wrong."""

    def __init__(self, path, reason: str):
        super().__init__(f"checkpoint {os.fspath(path)}: {reason}")
        self.path = os.fspath(path)
        self.reason = reason


@dataclass(frozen=True)
class Checkpoint:
    kind: str
    config: dict
    state_dicts: dict[str, dict[str, torch.Tensor]]  # {DEFAULT_STATE: ...} when saved as one
    metapaths: tuple[tuple[str, tuple[tuple[str, ...], ...]], ...]  # (name, type sequences)
    metric_version: int
    header: dict = field(repr=False)

    @property
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The only state dict (ValueError if the file holds several)."""
        if len(self.state_dicts) != 1:
            raise ValueError(f"checkpoint holds {len(self.state_dicts)} state dicts: {sorted(self.state_dicts)}")
        return next(iter(self.state_dicts.values()))

    @property
    def extra(self) -> dict:
        return self.header.get("extra", {})


def metapath_signature(metapaths=METAPATHS) -> list[dict]:
    """The meta-path list as stored in a header: names and type sequences (letters)."""
    return [{"name": p.name, "sequences": [[t.name for t in seq] for seq in p.sequences]} for p in metapaths]


def save_checkpoint(path, *, kind: str, config: Mapping, state_dict: Mapping, extra: Mapping | None = None) -> Path:
    """Write a checkpoint atomically (temp file in the same folder, then os.replace).

    `state_dict` is one {key: tensor} or several named ones ({"actor": {...}, "mge": {...}}).
    `config` and `extra` must be JSON-serialisable. Returns the path written.
    """
    import torch
    from safetensors.torch import save

    path = Path(path)
    if not isinstance(kind, str) or not kind.strip() or kind != kind.strip():
        raise ValueError(f"kind must be a non-empty name without surrounding spaces, got {kind!r}")
    state_dicts = _named_state_dicts(state_dict)
    tensors = {}
    for name, sd in state_dicts.items():
        for key, tensor in sd.items():
            if tensor.layout != torch.strided:
                raise TypeError(f"{name}/{key}: only dense tensors can be saved, got {tensor.layout}")
            tensors[f"{name}/{key}"] = (
                tensor.detach().cpu().contiguous().clone()
            )  # own storage: safetensors refuses shared memory
    header = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "config": dict(config),
        "metapaths": metapath_signature(),
        "metric_version": METRIC_VERSION,
        "torch_version": torch.__version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "extra": dict(extra or {}),
        "weights": {
            "sha256": _tensors_sha256(tensors.values()),
            "nbytes": sum(t.nbytes for t in tensors.values()),
            "tensors": {name: list(sd) for name, sd in state_dicts.items()},
        },
    }
    try:
        text = json.dumps(header, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ValueError(f"config and extra must be JSON-serialisable: {error}") from None
    try:
        blob = save(tensors, metadata={HEADER_KEY: text, HEADER_SHA_KEY: hashlib.sha256(text.encode()).hexdigest()})
    except (ValueError, TypeError, KeyError) as error:  # an unsupported dtype
        raise TypeError(f"cannot store these tensors as safetensors: {error}") from None
    with atomic_write(path, "wb") as f:  # a temporary file in the same folder, then os.replace
        f.write(blob)
    return path


def load_checkpoint(path, expected_kind: str | None = None) -> Checkpoint:
    """Read and check a checkpoint; CheckpointError says what is wrong with it.

    Refused: a missing or unreadable file, a file that is not a checkpoint, a truncated or
    corrupt one, a weights checksum mismatch, a format version this build does not read, a
    meta-path list or metric version other than this build's, and a kind other than
    `expected_kind` (if given).
    """
    header, read_weights = _read(path)
    _check_header(path, header, expected_kind)
    state_dicts = read_weights()
    metapaths = tuple((p["name"], tuple(tuple(s) for s in p["sequences"])) for p in header["metapaths"])
    return Checkpoint(header["kind"], header["config"], state_dicts, metapaths, header["metric_version"], header)


def check_checkpoint(path, expected_kind: str | None = None) -> dict:
    """The header of the checkpoint at `path` after every check `load_checkpoint` makes
    that needs no weights (the file, its prefix, header, size, format version, kind,
    meta-path list, metric version); CheckpointError as `load_checkpoint` raises it.
    Reads the header only and imports no torch."""
    header, _ = _read(path, weights=False)
    _check_header(path, header, expected_kind)
    return header


RENAMED_KINDS = {"wo-mpa": "wo-mask"}  # kinds saved under an older name: read as the new one


def _check_header(path, header: dict, expected_kind: str | None) -> None:
    """The header's fields against this build (CheckpointError naming `path`); a kind saved
    under an older name (RENAMED_KINDS) is read as its new one."""
    fail = lambda reason: CheckpointError(path, reason)  # noqa: E731
    kind = header["kind"] = RENAMED_KINDS.get(header.get("kind"), header.get("kind"))
    if not isinstance(kind, str) or not isinstance(header.get("config"), dict):
        raise fail("malformed header: 'kind' must be a string and 'config' an object")
    if expected_kind is not None and kind != expected_kind:
        raise fail(f"holds a {kind!r} checkpoint, expected {expected_kind!r}")
    difference = _metapath_difference(header.get("metapaths"), metapath_signature())
    if difference:
        raise fail(f"meta-path list differs from this build's METAPATHS: {difference}")
    if header.get("metric_version") != METRIC_VERSION:
        raise fail(
            f"saved with metric version {header.get('metric_version')!r}, this build has METRIC_VERSION "
            f"{METRIC_VERSION}: its training rewards and scores are not comparable"
        )


# ---- reading ----


def _read(path, weights: bool = True) -> tuple[dict, Callable[[], dict] | None]:
    """The header after the structural checks (what the file is, lengths, the header's
    checksum, format and version, the size of the weights) and, with `weights`, a function
    that decodes and checks the state dicts (None without: only the header is read).
    Version 1 or 2 by the first bytes."""
    fail = lambda reason: CheckpointError(path, reason)  # noqa: E731
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            data = f.read() if weights else _head(f)
    except FileNotFoundError:
        raise fail("no such file") from None
    except OSError as error:
        raise fail(f"cannot read the file: {error.strerror or error}") from None
    if not data:
        raise fail("empty file")
    v1 = data.startswith(V1_MAGIC) or (len(data) < len(V1_MAGIC) and V1_MAGIC.startswith(data))
    return (_read_v1 if v1 else _read_v2)(path, data, size, weights)


def _head(f: BinaryIO) -> bytes:
    """The file's first bytes up to the end of its header (either version)."""
    data = f.read(_V1_PREFIX.size)
    if data.startswith(V1_MAGIC) and len(data) == _V1_PREFIX.size:
        return data + f.read(_V1_PREFIX.unpack_from(data)[1])
    if len(data) >= _LENGTH.size and (length := _LENGTH.unpack_from(data)[0]) <= _MAX_HEADER:
        return data + f.read(max(0, _LENGTH.size + length - len(data)))
    return data


def _not_a_checkpoint(path, data: bytes) -> CheckpointError:
    hint = " (it looks like a zip / torch.save file)" if data.startswith(b"PK") else ""
    return CheckpointError(
        path, f"not an {CHECKPOINT_FORMAT} file: neither a safetensors file nor one starting with {V1_MAGIC!r}{hint}"
    )


def _parse_header(path, text, version: int) -> dict:
    """The header JSON if it is of this format and `version`, else CheckpointError."""
    fail = lambda reason: CheckpointError(path, reason)  # noqa: E731
    try:
        header = json.loads(text)
    except ValueError as error:
        raise fail(f"corrupt: the header is not valid JSON ({error})") from None
    if not isinstance(header, dict) or header.get("format") != CHECKPOINT_FORMAT:
        found = header.get("format") if isinstance(header, dict) else header
        raise fail(f"not an {CHECKPOINT_FORMAT} file: header format is {found!r}")
    if header.get("version") != version:
        raise fail(
            f"format version {header.get('version')!r}; this build reads {CHECKPOINT_FORMAT} version "
            f"{CHECKPOINT_VERSION} (safetensors) and the older version 1, each in its own layout"
        )
    index = header.get("weights")
    if not (
        isinstance(index, dict) and isinstance(index.get("nbytes"), int) and isinstance(index.get("tensors"), dict)
    ):
        raise fail("malformed header: no valid 'weights' entry")
    return header


def _check_size(path, have: int, need: int) -> None:
    if have < need:
        raise CheckpointError(path, f"truncated: the weights need {need} bytes, the file has {have}")
    if have > need:
        raise CheckpointError(path, f"corrupt: {have - need} unexpected bytes after the weights")


def _read_v2(path, data: bytes, size: int, weights: bool):
    """Version 2: a safetensors file whose metadata holds the header."""
    fail = lambda reason: CheckpointError(path, reason)  # noqa: E731
    if len(data) < _LENGTH.size:
        raise fail(f"truncated: {len(data)} bytes, shorter than the {_LENGTH.size}-byte length of a safetensors header")
    (length,) = _LENGTH.unpack_from(data)
    if length > _MAX_HEADER or data[_LENGTH.size : _LENGTH.size + 1] not in (b"{", b""):
        raise _not_a_checkpoint(path, data)
    end = _LENGTH.size + length
    if end > size:
        raise fail(f"truncated: the safetensors header needs {length} bytes, the file has {size - _LENGTH.size}")
    try:
        meta = json.loads(data[_LENGTH.size : end]).get("__metadata__") or {}
        text = meta.get(HEADER_KEY)
    except (ValueError, AttributeError) as error:
        raise fail(f"corrupt: the safetensors header is not a valid JSON object ({error})") from None
    if not isinstance(text, str):
        raise fail(f"not an {CHECKPOINT_FORMAT} file: a safetensors file without the {HEADER_KEY!r} metadata")
    if hashlib.sha256(text.encode()).hexdigest() != meta.get(HEADER_SHA_KEY):
        raise fail("corrupt: header checksum mismatch (the header bytes were changed or damaged)")
    header = _parse_header(path, text, 2)
    index = header["weights"]
    _check_size(path, size - end, index["nbytes"])
    if not weights:
        return header, None

    def read_weights() -> dict:
        from safetensors import SafetensorError
        from safetensors.torch import load

        try:
            tensors = load(data)
            state_dicts = {
                name: {key: tensors.pop(f"{name}/{key}") for key in keys} for name, keys in index["tensors"].items()
            }
        except (SafetensorError, KeyError, TypeError, AttributeError) as error:
            raise fail(f"malformed weights index in the header ({type(error).__name__}: {error})") from None
        if tensors:
            raise fail(f"malformed weights index in the header: tensors {sorted(tensors)} are in no state dict")
        if _tensors_sha256(t for sd in state_dicts.values() for t in sd.values()) != index.get("sha256"):
            raise fail("corrupt: weights checksum mismatch (SHA-256 of the tensors differs from the header's)")
        return state_dicts

    return header, read_weights


def _read_v1(path, data: bytes, size: int, weights: bool):
    """Version 1: the 48-byte prefix, the JSON header, the raw 64-byte aligned tensor bytes."""
    fail = lambda reason: CheckpointError(path, reason)  # noqa: E731
    if len(data) < _V1_PREFIX.size:
        raise fail(f"truncated: {len(data)} bytes, shorter than the {_V1_PREFIX.size}-byte prefix")
    _, header_length, header_sha = _V1_PREFIX.unpack_from(data)
    header_end = _V1_PREFIX.size + header_length
    if header_end > size:
        have = size - _V1_PREFIX.size
        raise fail(f"truncated: the header needs {header_length} bytes, the file has {have} after the prefix")
    header_bytes = data[_V1_PREFIX.size : header_end]
    if hashlib.sha256(header_bytes).digest() != header_sha:
        raise fail("corrupt: header checksum mismatch (the header bytes were changed or damaged)")
    header = _parse_header(path, header_bytes, 1)
    index = header["weights"]
    _check_size(path, size - header_end, index["nbytes"])
    if index.get("byteorder") != sys.byteorder:
        raise fail(f"weights are {index.get('byteorder')}-endian, this machine is {sys.byteorder}-endian")
    if not weights:
        return header, None

    def read_weights() -> dict:
        payload = data[header_end:]
        if hashlib.sha256(payload).hexdigest() != index.get("sha256"):
            raise fail("corrupt: weights checksum mismatch (SHA-256 of the payload differs from the header's)")
        try:
            return {
                name: {key: _v1_tensor(payload, entry) for key, entry in entries.items()}
                for name, entries in index["tensors"].items()
            }
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as error:
            raise fail(f"malformed weights index in the header ({type(error).__name__}: {error})") from None

    return header, read_weights


def _tensors_sha256(tensors) -> str:
    """SHA-256 of the tensors' bytes, one after the other (contiguous, native byte order)."""
    import torch

    digest = hashlib.sha256()
    for tensor in tensors:
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _named_state_dicts(state_dict: Mapping) -> dict[str, dict[str, torch.Tensor]]:
    import torch

    if not isinstance(state_dict, Mapping):
        raise TypeError(f"state_dict must be a mapping, got {type(state_dict).__name__}")
    values = list(state_dict.values())
    if all(isinstance(v, torch.Tensor) for v in values):
        return {DEFAULT_STATE: dict(state_dict)}
    if all(isinstance(v, Mapping) and all(isinstance(t, torch.Tensor) for t in v.values()) for v in values):
        return {str(name): dict(sd) for name, sd in state_dict.items()}
    raise TypeError("state_dict must map names to tensors, or names to such state dicts")


def _v1_tensor(payload: bytes, entry: dict) -> torch.Tensor:
    import torch

    dtype = _dtypes()[entry["dtype"]]
    shape = [int(s) for s in entry["shape"]]
    offset, nbytes = int(entry["offset"]), int(entry["nbytes"])
    numel = 1
    for s in shape:
        if s < 0:
            raise ValueError(f"negative dimension in shape {shape}")
        numel *= s
    if nbytes != numel * dtype.itemsize or offset < 0 or offset + nbytes > len(payload):
        raise ValueError(f"tensor of {entry['dtype']} {shape} at {offset}+{nbytes} does not fit the payload")
    if numel == 0:
        return torch.empty(shape, dtype=dtype)
    return torch.frombuffer(bytearray(payload[offset : offset + nbytes]), dtype=dtype).reshape(shape)


def _metapath_difference(saved, build: list[dict]) -> str:
    """'' when the saved meta-path list equals this build's, else what differs."""
    try:
        saved_map = {p["name"]: [list(s) for s in p["sequences"]] for p in saved}
        saved_names = [p["name"] for p in saved]
    except (KeyError, TypeError):
        return f"the file's list is malformed: {saved!r}"
    build_map = {p["name"]: p["sequences"] for p in build}
    build_names = [p["name"] for p in build]
    if saved_names == build_names and all(saved_map[n] == build_map[n] for n in build_names):
        return ""
    parts = []
    missing = [n for n in build_names if n not in saved_map]
    added = [n for n in saved_names if n not in build_map]
    if missing:
        parts.append(f"missing from the file: {', '.join(missing)}")
    if added:
        parts.append(f"not in this build: {', '.join(added)}")
    fmt = lambda seqs: " | ".join("-".join(s) for s in seqs)  # noqa: E731
    for n in build_names:
        if n in saved_map and saved_map[n] != build_map[n]:
            parts.append(f"{n} is {fmt(saved_map[n])} in the file, {fmt(build_map[n])} here")
    if not parts:
        parts.append(f"order differs: file {', '.join(saved_names)}, build {', '.join(build_names)}")
    return "; ".join(parts)
