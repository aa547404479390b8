"""Log export and third-party readability: the MCAP read by the official Foxglove classes and by Rerun's checker,
per-channel sequence numbers, tables for pandas (CSV/Parquet) and ULog read back with pyulog."""

from __future__ import annotations

import importlib
import subprocess
from collections import defaultdict
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader

from sitl_peg.recorder.synthetic import run_synthetic_match
from sitl_peg.replay.screenshot import rerun_executable


@pytest.fixture(scope="module")
def log_2v1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("export") / "two_vs_one.mcap"
    return run_synthetic_match(path, pursuers=2, duration_s=4.0, seed=5, breach_at_s=1.5).path


def _raw_messages(path: Path):
    """(schema, channel, message) with the mcap library's own reader, undecoded."""
    with open(path, "rb") as f:
        yield from make_reader(f).iter_messages()


def test_sequence_numbers_count_up_per_channel(log_2v1: Path) -> None:
    seqs: dict[str, list[int]] = defaultdict(list)
    for _, channel, message in _raw_messages(log_2v1):
        seqs[channel.topic].append(message.sequence)
    assert len(seqs) > 10
    for topic, s in seqs.items():
        assert s == list(range(1, len(s) + 1)), topic  # in log-time order: 1, 2, 3, ... without gaps


def test_official_foxglove_classes_decode_every_foxglove_channel(log_2v1: Path) -> None:
    """Each ``foxglove.*`` channel's embedded schema is the one shipped in ``foxglove-schemas-protobuf`` and
    every message parses with that package's class; the ``sitl_peg.*`` channels parse with the project's."""
    from sitl_peg.recorder import schemas as S

    decoded: dict[str, int] = defaultdict(int)
    for schema, channel, message in _raw_messages(log_2v1):
        package, _, name = schema.name.partition(".")
        if package == "foxglove":
            cls = getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)
            embedded = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            (mine,) = [f for f in embedded.file if f.name == cls.DESCRIPTOR.file.name]
            official = descriptor_pb2.FileDescriptorProto()
            cls.DESCRIPTOR.file.CopyToProto(official)
            assert mine == official, schema.name
        else:
            assert package == "sitl_peg", schema.name
            cls = S.message_class(name)
        msg = cls.FromString(message.data)
        assert msg.SerializeToString() == message.data, channel.topic  # every byte understood, none unknown
        decoded[schema.name] += 1
    assert {
        "foxglove.FrameTransforms",
        "foxglove.PoseInFrame",
        "foxglove.SceneUpdate",
        "foxglove.Log",
    } <= set(decoded)


def test_rerun_mcap_check_rates_every_channel_ok(log_2v1: Path) -> None:
    res = subprocess.run(
        [rerun_executable(), "mcap", "check", str(log_2v1)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    rows = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 5 and parts[1].isdigit():  # Status ID Chunks Topic Issues
            rows[parts[3]] = (parts[0], parts[4])
    with open(log_2v1, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert set(rows) == topics
    assert all(status == "ok" and issues == "—" for status, issues in rows.values()), rows
