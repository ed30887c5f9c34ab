"""Checkpoint file format: round trip, every refusal with its message, no pickle ever run."""

import hashlib
import json
import os
import pickle
import struct
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pytest
import torch

from aus_policy.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    DEFAULT_STATE,
    MAGIC,
    CheckpointError,
    check_checkpoint,
    load_checkpoint,
    metapath_signature,
    save_checkpoint,
)
from aus_policy.mge import MGE
from aus_sim.metapaths import METAPATHS
from aus_sim.metrics import METRIC_VERSION


@dataclass
class Config:
    dim: int = 16
    lr: float = 1e-4
    layers: int = 1
    hidden: list = field(default_factory=lambda: [32, 8])
    name: str = "tiny"


def tiny_mge() -> MGE:
    torch.manual_seed(0)
    return MGE(dim=8)


@pytest.fixture
def saved(tmp_path):
    path = tmp_path / "student.ckpt"
    save_checkpoint(path, kind="student", config=asdict(Config()), state_dict=tiny_mge().state_dict())
    return path


# Editing helpers: they know the layout (48-byte prefix, header, payload).
def split(path):
    data = path.read_bytes()
    _, length, _ = struct.unpack_from("<8sQ32s", data)
    return json.loads(data[48 : 48 + length]), data[48 + length :]


def rewrite(path, header, payload):
    """A well-formed file (valid checksums) with the given header: as if another build wrote it."""
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<8sQ32s", MAGIC, len(raw), hashlib.sha256(raw).digest()) + raw + payload)


def refused(path, *words, header_only=True, **kwargs) -> str:
    """load_checkpoint's message; with header_only, check_checkpoint (the header, no weights read) gives the same."""
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kwargs)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word in message, message
    if header_only:
        with pytest.raises(CheckpointError) as early:
            check_checkpoint(path, **kwargs)
        assert str(early.value) == message
    else:  # what only the weights show
        check_checkpoint(path, **kwargs)
    return message


def test_round_trip_single_state_dict(saved):
    model = tiny_mge()
    ckpt = load_checkpoint(saved, expected_kind="student")
    assert ckpt.kind == "student"
    assert ckpt.config == asdict(Config())
    assert list(ckpt.state_dicts) == [DEFAULT_STATE]
    expected = model.state_dict()
    assert list(ckpt.state_dict) == list(expected)
    for key, tensor in expected.items():
        assert ckpt.state_dict[key].dtype == tensor.dtype
        assert torch.equal(ckpt.state_dict[key], tensor), key
    fresh = MGE(dim=8)
    fresh.load_state_dict(ckpt.state_dict)  # strict: same keys and shapes
    assert ckpt.metric_version == METRIC_VERSION
    assert [name for name, _ in ckpt.metapaths] == [p.name for p in METAPATHS]
    assert ckpt.metapaths[1] == ("P2", (("S", "S"),))
    header = ckpt.header
    assert (header["format"], header["version"]) == (CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
    assert header["torch_version"] == torch.__version__ and header["created"]
    assert header["metapaths"] == metapath_signature()


def test_round_trip_named_state_dicts_dtypes_and_extra(tmp_path):
    path = tmp_path / "teacher.ckpt"
    tensors = {
        "f64": torch.randn(3, 2, dtype=torch.float64),
        "bf16": torch.randn(5).to(torch.bfloat16),
        "i64": torch.arange(7),
        "bool": torch.tensor([True, False, True]),
        "scalar": torch.tensor(2.5),
        "empty": torch.empty(0, 4),
        "strided": torch.arange(12.0).reshape(3, 4).t(),  # not contiguous
    }
    save_checkpoint(
        path, kind="teacher", config={"a": 1}, state_dict={"mge": tiny_mge().state_dict(), "misc": tensors},
        extra={"epoch": 12, "seed": 3},
    )
    ckpt = load_checkpoint(path, expected_kind="teacher")
    assert sorted(ckpt.state_dicts) == ["mge", "misc"]
    for key, tensor in tensors.items():
        got = ckpt.state_dicts["misc"][key]
        assert got.dtype == tensor.dtype and got.shape == tensor.shape and torch.equal(got, tensor), key
    assert ckpt.extra == {"epoch": 12, "seed": 3}
    with pytest.raises(ValueError, match="2 state dicts"):
        _ = ckpt.state_dict


def test_save_is_atomic_and_validates(tmp_path, saved):
    before = saved.read_bytes()
    with pytest.raises(ValueError, match="JSON-serialisable"):
        save_checkpoint(saved, kind="student", config={"f": object()}, state_dict={})
    with pytest.raises(TypeError):
        save_checkpoint(saved, kind="student", config={}, state_dict={"w": [1.0]})
    with pytest.raises(ValueError, match="kind"):
        save_checkpoint(saved, kind="", config={}, state_dict={})
    assert saved.read_bytes() == before  # a failed save leaves the old file
    assert os.listdir(tmp_path) == [saved.name]  # and no temp file


def test_missing_file(tmp_path):
    refused(tmp_path / "nope.ckpt", "no such file")


def test_not_a_checkpoint(tmp_path):
    path = tmp_path / "x.ckpt"
    path.write_text("hello, this is a text file\n")
    refused(path, "not an aus-checkpoint file")
    path.write_bytes(b"")
    refused(path, "empty file")
    torch.save(tiny_mge().state_dict(), path)  # a plain torch.save file
    refused(path, "not an aus-checkpoint file", "torch.save")


@pytest.mark.parametrize("keep", [5, 40, 100, -1])
def test_truncated(saved, keep):
    data = saved.read_bytes()
    saved.write_bytes(data[:keep])
    refused(saved, "truncated")


def test_flipped_weight_byte_is_a_checksum_mismatch(saved):
    data = bytearray(saved.read_bytes())
    data[-10] ^= 0xFF
    saved.write_bytes(bytes(data))
    refused(saved, "weights checksum mismatch", header_only=False)


def test_flipped_header_byte_is_detected(saved):
    data = bytearray(saved.read_bytes())
    data[60] ^= 0x01
    saved.write_bytes(bytes(data))
    refused(saved, "header checksum mismatch")


def test_trailing_bytes(saved):
    saved.write_bytes(saved.read_bytes() + b"junk")
    refused(saved, "unexpected bytes")


def test_other_format_version(saved):
    header, payload = split(saved)
    rewrite(saved, {**header, "version": 2}, payload)
    message = refused(saved, "format version 2", f"version {CHECKPOINT_VERSION}")
    assert "reads" in message


def test_other_metapath_list(saved):
    header, payload = split(saved)
    paths = header["metapaths"]
    rewrite(saved, {**header, "metapaths": paths + [{"name": "P5", "sequences": [["T", "T"]]}]}, payload)
    refused(saved, "meta-path list differs", "not in this build: P5")
    rewrite(saved, {**header, "metapaths": paths[:3]}, payload)
    refused(saved, "missing from the file: P4")
    changed = [dict(p) for p in paths]
    changed[3] = {"name": "P4", "sequences": [["S", "D", "D"]]}
    rewrite(saved, {**header, "metapaths": changed}, payload)
    refused(saved, "P4 is S-D-D in the file, S-D-S here")
    rewrite(saved, {**header, "metapaths": paths[::-1]}, payload)
    refused(saved, "order differs")


def test_other_metric_version(saved):
    header, payload = split(saved)
    rewrite(saved, {**header, "metric_version": METRIC_VERSION + 1}, payload)
    refused(saved, f"metric version {METRIC_VERSION + 1}", f"METRIC_VERSION {METRIC_VERSION}")


def test_wrong_kind(saved):
    refused(saved, "'student'", "expected 'teacher'", expected_kind="teacher")


def test_malformed_weights_index(saved):
    header, payload = split(saved)
    key = next(iter(header["weights"]["tensors"]["model"]))
    header["weights"]["tensors"]["model"][key]["shape"] = [10**6]
    rewrite(saved, header, payload)
    refused(saved, "malformed weights index", header_only=False)


class Evil:
    marker = None

    def __reduce__(self):
        return (open, (str(Evil.marker), "w"))  # loading would create the marker file


def test_never_unpickles(tmp_path):
    Evil.marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    path.write_bytes(pickle.dumps({"w": Evil()}))
    refused(path, "not an aus-checkpoint file")
    torch.save({"w": Evil()}, path)
    refused(path, "not an aus-checkpoint file")
    # A well-formed checkpoint whose payload is a pickle: read as raw bytes, never run.
    good = tmp_path / "good.ckpt"
    save_checkpoint(good, kind="student", config={}, state_dict={})
    header, _ = split(good)
    payload = pickle.dumps(Evil())
    header["weights"].update(
        sha256=hashlib.sha256(payload).hexdigest(), nbytes=len(payload),
        tensors={"model": {"w": {"dtype": "uint8", "shape": [len(payload)], "offset": 0, "nbytes": len(payload)}}},
    )
    rewrite(path, header, payload)
    ckpt = load_checkpoint(path)
    assert bytes(ckpt.state_dict["w"].numpy()) == payload
    assert not Evil.marker.exists()


def test_the_header_check_reads_no_weights_and_imports_no_torch(tmp_path):
    """A command checks a checkpoint in well under a second, before torch and the weights load:
    a bad path or header is refused by the registry without importing torch."""
    code = (
        "import sys\n"
        "from aus_policy.registry import check_policy_name, make_policy\n"
        "check_policy_name('student:models/student.ckpt')\n"
        "for name in ('student:models/teacher.ckpt', 'teacher:/no/such.ckpt', 'student:README.md'):\n"
        "    try:\n"
        "        make_policy(name)\n"
        "    except ValueError as error:\n"
        "        print(error)\n"
        "print('torch' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [
        "checkpoint models/teacher.ckpt: holds a 'teacher' checkpoint, expected 'student'",
        "checkpoint /no/such.ckpt: no such file",
        "checkpoint README.md: not an aus-checkpoint file: it does not start with b'AUSCKPT\\n'",
        "False",
    ]
