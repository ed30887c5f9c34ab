"""Checkpoints: one versioned file holding a learned policy's config, weights, meta-path
list and metric version (`save_checkpoint`, `load_checkpoint`).

File layout (format "aus-checkpoint", version 1). No pickle anywhere: the header is JSON
and the weights are raw tensor bytes, so loading never runs code from the file.

    offset 0    8 bytes   magic b"AUSCKPT\\n"
    offset 8    8 bytes   H, the header length, unsigned little-endian
    offset 16   32 bytes  SHA-256 of the header bytes
    offset 48   H bytes   header, UTF-8 JSON (readable with `head -c`)
    offset 48+H           weights payload: raw little-endian tensor bytes, 64-byte aligned

The 48-byte prefix is fixed for all versions; everything after it may change with
`CHECKPOINT_VERSION`. Header fields:

    format, version       "aus-checkpoint", 1
    kind                  what the weights are for: "student", "teacher", "cgppo", ...
    config                the model's config (a dataclass's asdict), JSON
    metapaths             [{"name": "P1", "sequences": [["S", "D", "I", "T", "S"], ...]}, ...]
    metric_version        aus_sim.metrics.METRIC_VERSION at save time
    torch_version, created (UTC ISO 8601), extra (free JSON)
    weights               {"sha256", "nbytes", "byteorder",
                           "tensors": {state dict name: {key: {"dtype", "shape", "offset", "nbytes"}}}}

A loaded file must match this build: same format version, same meta-path names and type
sequences (descriptions may differ), same metric version. JSON turns tuples into lists.
`check_checkpoint` makes every check but the weights' checksum and shapes from the prefix,
the header and the file size alone, without importing torch: a command checks the
checkpoints it is given with it before loading anything (torch and the weights take seconds).
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import os
import struct
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from aus_sim.metapaths import METAPATHS
from aus_sim.metrics import METRIC_VERSION
from aus_sim.outputs import atomic_write

if TYPE_CHECKING:  # torch is imported where tensors are made: check_checkpoint needs none
    import torch

CHECKPOINT_FORMAT = "aus-checkpoint"
CHECKPOINT_VERSION = 1
MAGIC = b"AUSCKPT\n"
_PREFIX = struct.Struct("<8sQ32s")  # magic, header length, header SHA-256
_ALIGN = 64
DEFAULT_STATE = "model"  # the name a single state dict is stored under



@functools.cache
def _dtypes() -> dict:
    """{name: torch dtype} of the tensors a checkpoint may hold (torch is imported on first use)."""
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

    path = Path(path)
    if not isinstance(kind, str) or not kind.strip() or kind != kind.strip():
        raise ValueError(f"kind must be a non-empty name without surrounding spaces, got {kind!r}")
    state_dicts = _named_state_dicts(state_dict)
    index, chunks, offset = {}, [], 0
    for name, sd in state_dicts.items():
        index[name] = {}
        for key, tensor in sd.items():
            data = _tensor_bytes(tensor, f"{name}/{key}")
            pad = -offset % _ALIGN
            chunks += [b"\0" * pad, data]
            offset += pad
            index[name][key] = {
                "dtype": str(tensor.dtype).removeprefix("torch."),
                "shape": list(tensor.shape),
                "offset": offset,
                "nbytes": len(data),
            }
            offset += len(data)
    payload = b"".join(chunks)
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
            "sha256": hashlib.sha256(payload).hexdigest(),
            "nbytes": len(payload),
            "byteorder": sys.byteorder,
            "tensors": index,
        },
    }
    try:
        header_bytes = json.dumps(header, allow_nan=False).encode()
    except (TypeError, ValueError) as error:
        raise ValueError(f"config and extra must be JSON-serialisable: {error}") from None
    _write_atomically(path, header_bytes, payload)
    return path


def load_checkpoint(path, expected_kind: str | None = None) -> Checkpoint:
    """Read and check a checkpoint; CheckpointError says what is wrong with it.

    Refused: a missing or unreadable file, a file that is not a checkpoint, a truncated or
    corrupt one, a weights checksum mismatch, another format version, a meta-path list or
    metric version other than this build's, and a kind other than `expected_kind` (if given).
    """
    header, payload = _read(path)
    fail = lambda reason: CheckpointError(path, reason)
    _check_header(path, header, expected_kind)
    weights, kind = header["weights"], header["kind"]
    state_dicts = {}
    try:
        for name, entries in weights["tensors"].items():
            state_dicts[name] = {key: _tensor_from(payload, entry) for key, entry in entries.items()}
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as error:
        raise fail(f"malformed weights index in the header ({type(error).__name__}: {error})") from None
    metapaths = tuple((p["name"], tuple(tuple(s) for s in p["sequences"])) for p in header["metapaths"])
    return Checkpoint(kind, header["config"], state_dicts, metapaths, header["metric_version"], header)


def check_checkpoint(path, expected_kind: str | None = None) -> dict:
    """The header of the checkpoint at `path` after every check `load_checkpoint` makes
    that needs no weights (the file, its prefix, header, size, format version, kind,
    meta-path list, metric version, byte order); CheckpointError as `load_checkpoint`
    raises it. Reads the header only and imports no torch."""
    header, _ = _read(path, payload=False)
    _check_header(path, header, expected_kind)
    return header


def _check_header(path, header: dict, expected_kind: str | None) -> None:
    """The header's fields against this build (CheckpointError naming `path`)."""
    fail = lambda reason: CheckpointError(path, reason)
    kind = header.get("kind")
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
    weights = header["weights"]
    if weights.get("byteorder") != sys.byteorder:
        raise fail(f"weights are {weights.get('byteorder')}-endian, this machine is {sys.byteorder}-endian")


# ---- layout ----


def _write_atomically(path: Path, header_bytes: bytes, payload: bytes) -> None:
    prefix = _PREFIX.pack(MAGIC, len(header_bytes), hashlib.sha256(header_bytes).digest())
    with atomic_write(path, "wb") as f:  # a temporary file in the same folder, then os.replace
        f.write(prefix + header_bytes + payload)


def _read(path, payload: bool = True) -> tuple[dict, bytes | None]:
    """Header and payload of a file after the structural checks: magic, lengths, both
    checksums, version. payload=False reads the prefix and the header only (the payload's
    length from the file size; its checksum is not checked) and returns None for it."""
    fail = lambda reason: CheckpointError(path, reason)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            data = f.read(_PREFIX.size)
            if data.startswith(MAGIC) and len(data) == _PREFIX.size:
                header_length = _PREFIX.unpack_from(data)[1]
                if _PREFIX.size + header_length <= size:
                    data += f.read(header_length) + (f.read() if payload else b"")
    except FileNotFoundError:
        raise fail("no such file") from None
    except OSError as error:
        raise fail(f"cannot read the file: {error.strerror or error}") from None

    if not data:
        raise fail("empty file")
    if not data.startswith(MAGIC):
        if MAGIC.startswith(data):
            raise fail(f"truncated: {len(data)} bytes, shorter than the {_PREFIX.size}-byte prefix")
        hint = " (it looks like a zip / torch.save file)" if data.startswith(b"PK") else ""
        raise fail(f"not an {CHECKPOINT_FORMAT} file: it does not start with {MAGIC!r}{hint}")
    if len(data) < _PREFIX.size:
        raise fail(f"truncated: {len(data)} bytes, shorter than the {_PREFIX.size}-byte prefix")
    _, header_length, header_sha = _PREFIX.unpack_from(data)
    header_end = _PREFIX.size + header_length
    if header_end > size:
        have = size - _PREFIX.size
        raise fail(f"truncated: the header needs {header_length} bytes, the file has {have} after the prefix")
    header_bytes = data[_PREFIX.size : header_end]
    if hashlib.sha256(header_bytes).digest() != header_sha:
        raise fail("corrupt: header checksum mismatch (the header bytes were changed or damaged)")
    try:
        header = json.loads(header_bytes)
    except ValueError as error:
        raise fail(f"corrupt: the header is not valid JSON ({error})") from None
    if not isinstance(header, dict) or header.get("format") != CHECKPOINT_FORMAT:
        found = header.get("format") if isinstance(header, dict) else header
        raise fail(f"not an {CHECKPOINT_FORMAT} file: header format is {found!r}")
    if header.get("version") != CHECKPOINT_VERSION:
        raise fail(
            f"format version {header.get('version')!r}; this build reads {CHECKPOINT_FORMAT} "
            f"version {CHECKPOINT_VERSION} only"
        )

    weights = header.get("weights")
    valid = isinstance(weights, dict) and isinstance(weights.get("nbytes"), int)
    if not (valid and isinstance(weights.get("tensors"), dict)):
        raise fail("malformed header: no valid 'weights' entry")
    payload_size = size - header_end
    if payload_size < weights["nbytes"]:
        raise fail(f"truncated: the weights need {weights['nbytes']} bytes, the file has {payload_size}")
    if payload_size > weights["nbytes"]:
        raise fail(f"corrupt: {payload_size - weights['nbytes']} unexpected bytes after the weights")
    if not payload:
        return header, None
    weights_bytes = data[header_end:]
    if len(weights_bytes) != payload_size or hashlib.sha256(weights_bytes).hexdigest() != weights.get("sha256"):
        raise fail("corrupt: weights checksum mismatch (SHA-256 of the payload differs from the header's)")
    return header, weights_bytes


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


def _tensor_bytes(tensor: torch.Tensor, name: str) -> bytes:
    import torch

    if tensor.layout != torch.strided:
        raise TypeError(f"{name}: only dense tensors can be saved, got {tensor.layout}")
    if str(tensor.dtype).removeprefix("torch.") not in _dtypes():
        raise TypeError(f"{name}: unsupported dtype {tensor.dtype}")
    return tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()


def _tensor_from(payload: bytes, entry: dict) -> torch.Tensor:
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
    fmt = lambda seqs: " | ".join("-".join(s) for s in seqs)
    for n in build_names:
        if n in saved_map and saved_map[n] != build_map[n]:
            parts.append(f"{n} is {fmt(saved_map[n])} in the file, {fmt(build_map[n])} here")
    if not parts:
        parts.append(f"order differs: file {', '.join(saved_names)}, build {', '.join(build_names)}")
    return "; ".join(parts)
