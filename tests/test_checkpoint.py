"""Checkpoint file format: round trip, every refusal with its message, no pickle ever run;
version 2 (safetensors) is written, version 1 files (models/*.ckpt) still load."""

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
    HEADER_KEY,
    HEADER_SHA_KEY,
    V1_MAGIC,
    CheckpointError,
    check_checkpoint,
    load_checkpoint,
    metapath_signature,
    save_checkpoint,
)
from aus_policy.mge import MGE
from aus_sim.metapaths import METAPATHS
from aus_sim.metrics import METRIC_VERSION

MODELS = Path(__file__).resolve().parents[1] / "models"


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


# Editing helpers: they know the layouts. Version 2: a safetensors file (8-byte header length,
# JSON header with the tensor index and __metadata__, tensor bytes); version 1: the 48-byte
# prefix, the JSON header, the payload.
def split(path):
    """(header, safetensors tensor index, tensor bytes) of a version 2 file."""
    data = path.read_bytes()
    (length,) = struct.unpack_from("<Q", data)
    index = json.loads(data[8 : 8 + length])
    meta = index.pop("__metadata__")
    return json.loads(meta[HEADER_KEY]), index, data[8 + length :]


def rewrite(path, header, index, tensor_bytes):
    """A well-formed version 2 file (valid header checksum) with the given header: as if another build wrote it."""
    text = json.dumps(header)
    meta = {HEADER_KEY: text, HEADER_SHA_KEY: hashlib.sha256(text.encode()).hexdigest()}
    raw = json.dumps({"__metadata__": meta, **index}).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + tensor_bytes)


def split_v1(path):
    data = path.read_bytes()
    _, length, _ = struct.unpack_from("<8sQ32s", data)
    return json.loads(data[48 : 48 + length]), data[48 + length :]


def rewrite_v1(path, header, payload):
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<8sQ32s", V1_MAGIC, len(raw), hashlib.sha256(raw).digest()) + raw + payload)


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
        path,
        kind="teacher",
        config={"a": 1},
        state_dict={"mge": tiny_mge().state_dict(), "misc": tensors},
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
    data[data.index(b"student")] ^= 0x01  # still valid JSON: only the checksum tells
    saved.write_bytes(bytes(data))
    refused(saved, "header checksum mismatch")


def test_trailing_bytes(saved):
    saved.write_bytes(saved.read_bytes() + b"junk")
    refused(saved, "unexpected bytes")


def test_other_format_version(saved):
    header, index, data = split(saved)
    rewrite(saved, {**header, "version": 3}, index, data)
    message = refused(saved, "format version 3", f"version {CHECKPOINT_VERSION}")
    assert "reads" in message and "version 1" in message


def test_other_metapath_list(saved):
    header, index, data = split(saved)
    paths = header["metapaths"]
    rewrite(saved, {**header, "metapaths": paths + [{"name": "P5", "sequences": [["T", "T"]]}]}, index, data)
    refused(saved, "meta-path list differs", "not in this build: P5")
    rewrite(saved, {**header, "metapaths": paths[:3]}, index, data)
    refused(saved, "missing from the file: P4")
    changed = [dict(p) for p in paths]
    changed[3] = {"name": "P4", "sequences": [["S", "D", "D"]]}
    rewrite(saved, {**header, "metapaths": changed}, index, data)
    refused(saved, "P4 is S-D-D in the file, S-D-S here")
    rewrite(saved, {**header, "metapaths": paths[::-1]}, index, data)
    refused(saved, "order differs")


def test_other_metric_version(saved):
    header, index, data = split(saved)
    rewrite(saved, {**header, "metric_version": METRIC_VERSION + 1}, index, data)
    refused(saved, f"metric version {METRIC_VERSION + 1}", f"METRIC_VERSION {METRIC_VERSION}")


def test_wrong_kind(saved):
    refused(saved, "'student'", "expected 'teacher'", expected_kind="teacher")


def test_a_renamed_kind_reads_as_its_new_name_and_its_old_policy_name_says_so(tmp_path):
    from aus_policy.registry import check_policy_name

    path = save_checkpoint(tmp_path / "old.ckpt", kind="wo-mpa", config={}, state_dict=tiny_mge().state_dict())
    assert load_checkpoint(path, expected_kind="wo-mask").kind == "wo-mask"
    assert check_checkpoint(path)["kind"] == "wo-mask"
    check_policy_name(f"wo-mask:{path}")
    with pytest.raises(
        ValueError, match="the kind 'wo-mpa' is now 'wo-mask'.*the paper's w/o MPA is the teacher alone"
    ):
        check_policy_name(f"wo-mpa:{path}")


def test_malformed_weights_index(saved):
    header, index, data = split(saved)
    key = f"model/{header['weights']['tensors']['model'][0]}"
    rewrite(saved, header, {**index, key: {**index[key], "shape": [10**6]}}, data)  # safetensors' own index
    refused(saved, "malformed weights index", header_only=False)
    missing = {
        **header,
        "weights": {
            **header["weights"],
            "tensors": {"model": [*header["weights"]["tensors"]["model"], "extra.weight"]},
        },
    }
    rewrite(saved, missing, index, data)
    refused(saved, "malformed weights index", "extra.weight", header_only=False)
    unlisted = {
        **header,
        "weights": {**header["weights"], "tensors": {"model": header["weights"]["tensors"]["model"][1:]}},
    }
    rewrite(saved, unlisted, index, data)
    refused(saved, "in no state dict", header_only=False)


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
    # A well-formed checkpoint whose tensor bytes are a pickle: read as raw bytes, never run.
    payload = pickle.dumps(Evil())
    save_checkpoint(
        path, kind="student", config={}, state_dict={"w": torch.frombuffer(bytearray(payload), dtype=torch.uint8)}
    )
    ckpt = load_checkpoint(path)
    assert bytes(ckpt.state_dict["w"].numpy()) == payload
    assert not Evil.marker.exists()


def test_the_header_check_reads_no_weights_and_imports_no_torch(tmp_path):
    """A command checks a checkpoint in well under a second, before torch and the weights load:
    a bad path or header is refused by the registry without importing torch."""
    v2 = tmp_path / "v2.ckpt"
    save_checkpoint(v2, kind="student", config={}, state_dict=tiny_mge().state_dict())
    code = (
        "import sys\n"
        "from aus_policy.registry import check_policy_name, make_policy\n"
        "check_policy_name('student:models/student.ckpt')\n"
        f"check_policy_name('student:{v2}')\n"
        "for name in ('student:models/teacher.ckpt', 'teacher:/no/such.ckpt', 'student:README.md'):\n"
        "    try:\n"
        "        make_policy(name)\n"
        "    except ValueError as error:\n"
        "        print(error)\n"
        "print('torch' in sys.modules)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [
        "checkpoint models/teacher.ckpt: holds a 'teacher' checkpoint, expected 'student'",
        "checkpoint /no/such.ckpt: no such file",
        "checkpoint README.md: not an aus-checkpoint file: neither a safetensors file nor one starting with b'AUSCKPT\\n'",
        "False",
    ]


def test_a_saved_file_is_plain_safetensors(saved):
    from safetensors import safe_open

    with safe_open(saved, framework="pt") as f:
        header = json.loads(f.metadata()[HEADER_KEY])
        assert sorted(f.keys()) == sorted(f"model/{key}" for key in header["weights"]["tensors"]["model"])
        expected = tiny_mge().state_dict()
        for key in expected:
            assert torch.equal(f.get_tensor(f"model/{key}"), expected[key]), key


def test_version_1_files_still_load_and_resave_as_version_2(tmp_path):
    old = load_checkpoint(MODELS / "student.ckpt", expected_kind="student")
    assert old.header["version"] == 1 and check_checkpoint(MODELS / "student.ckpt")["version"] == 1
    path = save_checkpoint(
        tmp_path / "student.ckpt", kind=old.kind, config=old.config, state_dict=old.state_dicts, extra=old.extra
    )
    new = load_checkpoint(path, expected_kind="student")
    assert new.header["version"] == CHECKPOINT_VERSION == 2
    assert (new.config, new.extra, new.metapaths, list(new.state_dicts)) == (
        old.config,
        old.extra,
        old.metapaths,
        list(old.state_dicts),
    )
    for name, sd in old.state_dicts.items():
        assert list(new.state_dicts[name]) == list(sd)
        for key, tensor in sd.items():
            assert torch.equal(new.state_dicts[name][key], tensor), key


@pytest.fixture
def saved_v1(tmp_path):
    path = tmp_path / "old.ckpt"
    path.write_bytes((MODELS / "cgppo.ckpt").read_bytes())
    return path


@pytest.mark.parametrize("keep", [5, 40, 100, -1])
def test_version_1_truncated(saved_v1, keep):
    saved_v1.write_bytes(saved_v1.read_bytes()[:keep])
    refused(saved_v1, "truncated")


def test_version_1_damage_is_detected(saved_v1):
    data = bytearray(saved_v1.read_bytes())
    data[-10] ^= 0xFF
    saved_v1.write_bytes(bytes(data))
    refused(saved_v1, "weights checksum mismatch", header_only=False)
    data[-10] ^= 0xFF
    data[60] ^= 0x01
    saved_v1.write_bytes(bytes(data))
    refused(saved_v1, "header checksum mismatch")


def test_version_1_layout_claiming_another_version_or_byte_order(saved_v1):
    header, payload = split_v1(saved_v1)
    rewrite_v1(saved_v1, {**header, "version": 2}, payload)
    refused(saved_v1, "format version 2", "older version 1")
    rewrite_v1(saved_v1, {**header, "weights": {**header["weights"], "byteorder": "big"}}, payload)
    refused(saved_v1, "big-endian")
    rewrite_v1(saved_v1, header, payload)
    assert load_checkpoint(saved_v1, expected_kind="cgppo").header["version"] == 1
