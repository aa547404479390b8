"""Rerun review: conversion checked with rerun's own tools (rrd verify, RrdReader), raw MCAP in Rerun, screenshot."""

from __future__ import annotations

import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rc

from sitl_peg.recorder.reader import FlightLog
from sitl_peg.recorder.synthetic import run_synthetic_match
from sitl_peg.replay.cli import main as replay_main
from sitl_peg.replay.convert import convert_log
from sitl_peg.replay.screenshot import rerun_executable, vulkan_available

RERUN = rerun_executable()


def _verify(rrd: Path) -> None:
    out = subprocess.run(
        [RERUN, "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def _entities(rrd: Path) -> tuple[dict[str, set[str]], dict[str, int], dict[str, list]]:
    """entity -> archetypes, entity -> rows, entity -> record batches (rerun's own reader)."""
    arche: dict[str, set[str]] = defaultdict(set)
    rows: dict[str, int] = defaultdict(int)
    batches: dict[str, list] = defaultdict(list)
    for ch in rc.RrdReader(rrd).stream().to_chunks():
        rb = ch.to_record_batch()
        for f in rb.schema:
            a = (f.metadata or {}).get(b"rerun:archetype")
            if a:
                arche[ch.entity_path].add(a.decode().rsplit(".", 1)[-1])
        rows[ch.entity_path] += ch.num_rows
        batches[ch.entity_path].append(rb)
    return arche, rows, batches


@pytest.fixture(scope="module")
def log_1v1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "one_vs_one.mcap"
    run_synthetic_match(path, pursuers=1, duration_s=15.0, seed=5, breach_at_s=7.0)
    return path


@pytest.fixture(scope="module")
def rrd_1v1(log_1v1: Path) -> Path:
    stats = convert_log(log_1v1, log_1v1.with_suffix(".rrd"))
    assert stats.vehicles == ("evader", "pursuer_0")
    return stats.rrd_path


def test_conversion_verifies_and_holds_the_layout(rrd_1v1: Path) -> None:
    _verify(rrd_1v1)
    arche, rows, _ = _entities(rrd_1v1)
    expected = {
        "/world": "ViewCoordinates",
        "/world/arena": "Boxes3D",
        "/world/vehicles/evader": "Transform3D",
        "/world/vehicles/pursuer_0/body": "Boxes3D",
        "/world/trails/evader": "LineStrips3D",
        "/world/predictions/pursuer_0": "LineStrips3D",
        "/world/predictions/pursuer_0/opponents": "LineStrips3D",
        "/world/captures": "Points3D",
        "/world/breaches": "Points3D",
        "/plots/distance/pursuer_0": "Scalars",
        "/plots/points/evader": "Scalars",
        "/plots/score/pursuer_sets": "Scalars",
        "/plots/solver/evader": "Scalars",
        "/events": "TextLog",
    }
    for entity, archetype in expected.items():
        assert archetype in arche[entity], (entity, arche.get(entity))
    assert rows["/world/vehicles/evader"] == 15 * 50 + 1  # every truth sample
    assert (
        rows["/world/predictions/pursuer_0"] == 15 * 10 + 1 + 1
    )  # every replanning step + static style row
    assert rows["/world/breaches"] == 1 + 1  # the one breach (+ style row)


def test_recording_holds_the_logged_values(log_1v1: Path, rrd_1v1: Path) -> None:
    _, _, batches = _entities(rrd_1v1)
    t_rrd, xyz_rrd = [], []
    for rb in batches["/world/vehicles/evader"]:
        names = rb.schema.names
        if "Transform3D:translation" not in names:
            continue
        t_rrd += [v / 1e9 for v in rb.column("sim_time").cast("int64").to_pylist()]
        xyz_rrd += rb.column("Transform3D:translation").to_pylist()
    order = np.argsort(t_rrd)
    xyz = np.array([x[0] for x in np.array(xyz_rrd, dtype=object)[order]], dtype=float)
    poses = FlightLog(log_1v1).messages("/evader/pose")
    truth = np.array(
        [[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in poses]
    )
    assert np.allclose(np.array(t_rrd)[order], [t for t, _ in poses], atol=1e-9)
    assert np.allclose(xyz, truth, atol=1e-5)  # Rerun stores f32


def test_truncated_log_still_converts(log_1v1: Path, tmp_path: Path) -> None:
    data = log_1v1.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    stats = convert_log(cut, tmp_path / "cut.rrd")
    assert not stats.intact_source and 0 < stats.sim_duration_s < 15.0
    _verify(stats.rrd_path)
    _, rows, _ = _entities(stats.rrd_path)
    assert 0 < rows["/world/vehicles/evader"] < 15 * 50


def test_replay_cli_save(
    log_1v1: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "saved.rrd"
    assert replay_main([str(log_1v1), "--save", str(out)]) == 0
    assert out.is_file() and "wrote" in capsys.readouterr().out
    _verify(out)
    assert replay_main([str(tmp_path / "nope.mcap"), "--save", str(out)]) == 2
    assert "no such log file" in capsys.readouterr().err


def test_raw_mcap_opens_in_rerun_natively(log_1v1: Path, tmp_path: Path) -> None:
    """Rerun's own MCAP importer decodes the Foxglove schemas: transforms, poses and the event log."""
    raw = tmp_path / "raw.rrd"
    res = subprocess.run(
        [RERUN, "mcap", "convert", str(log_1v1), "-o", str(raw)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    arche, _, _ = _entities(raw)
    assert "Transform3D" in arche["/tf"]
    assert "InstancePoses3D" in arche["/evader/pose"]
    assert "TextLog" in arche["/events"]


@pytest.mark.vulkan
@pytest.mark.skipif(
    not vulkan_available(),
    reason="no Vulkan driver: apt-get install mesa-vulkan-drivers libvulkan1",
)
def test_headless_screenshot_shows_the_scene(log_1v1: Path, tmp_path: Path) -> None:
    png = tmp_path / "shot.png"
    # `sitl-peg replay --screenshot` exits 0 only if no view reported an error
    rc = replay_main(
        [
            str(log_1v1),
            "--save",
            str(tmp_path / "s.rrd"),
            "--screenshot",
            str(png),
            "--at",
            "6",
        ]
    )
    assert rc == 0
    from PIL import Image  # pillow comes with rerun-sdk

    img = np.asarray(Image.open(png).convert("RGB"))
    h, w, _ = img.shape
    left = (
        img[int(h * 0.06) : int(h * 0.9), : int(w * 0.55), :].reshape(-1, 3).astype(int)
    )  # the 3-D view only
    evader = np.all(np.abs(left - np.array([255, 80, 40])) < 40, axis=1).sum()
    pursuer = np.all(np.abs(left - np.array([30, 144, 255])) < 40, axis=1).sum()
    assert evader > 50 and pursuer > 50, (
        evader,
        pursuer,
    )  # both vehicles' bodies/trails drawn


@pytest.mark.slow
def test_a_real_run_log_checks_summarises_and_converts(tmp_path: Path) -> None:
    """End to end on a log written by `sitl-peg run` (vehicle processes, MAVSDK, guidance workers)."""
    import json
    import sys

    from sitl_peg.recorder.check import check_log
    from sitl_peg.recorder.summary import reconstruct_scoreboard, summarize_log

    mission = Path(__file__).resolve().parents[1] / "missions" / "quick_one_vs_one.toml"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl_peg.cli",
            "run",
            str(mission),
            "--speed-factor",
            "4",
            "--log-dir",
            str(tmp_path),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    (mcap,) = tmp_path.glob("*.mcap")
    report = check_log(mcap)
    assert report.intact
    counts = {t.topic: t for t in report.topics}
    for v in ("pursuer", "evader"):
        assert counts[f"/{v}/pose"].rate_hz == pytest.approx(
            50, rel=0.1
        )  # truth stream
        assert (
            counts[f"/{v}/solver"].messages > 0
            and counts[f"/{v}/setpoint"].messages > 0
        )
    printed = json.loads(next(tmp_path.glob("*.result.json")).read_text())
    board = reconstruct_scoreboard(mcap)
    assert (
        board == printed["scoreboard"]
    )  # the scoreboard the run printed, rebuilt from the log alone
    assert summarize_log(mcap)["scoreboard"] == board
    stats = convert_log(mcap, tmp_path / "run.rrd")
    _verify(stats.rrd_path)
    arche, _, _ = _entities(stats.rrd_path)
    assert (
        "Transform3D" in arche["/world/vehicles/evader"]
        and "LineStrips3D" in arche["/world/predictions/pursuer"]
    )
