"""``sitl-peg run`` rejects bad input before anything starts (no vehicle process, no log)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from sitl_peg.guidance.base import Role
from sitl_peg.orchestrator import MissionLoadError, prepare, run_match

REPO = Path(__file__).resolve().parent.parent
QUICK = REPO / "missions" / "quick_one_vs_one.toml"


def _children() -> set[int]:
    return {p.pid for p in psutil.Process().children(recursive=True)}


def test_every_shipped_mission_prepares_its_guidance():
    for name in ("quick_one_vs_one", "one_vs_one", "two_vs_one", "three_vs_one"):
        mission, guidances = prepare(REPO / "missions" / f"{name}.toml")
        assert set(guidances) == {v.name for v in mission.vehicles}
        for v in mission.vehicles:
            assert guidances[v.name].role is v.role


def test_bad_guidance_parameter_is_named_and_nothing_starts(tmp_path):
    text = QUICK.read_text().replace("level_k = 0", "level_k = -3", 1)
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    before = _children()
    with pytest.raises(MissionLoadError, match=r"vehicles\[0\]\.guidance"):
        run_match(bad, log_dir=tmp_path / "logs", quiet=True)
    assert not (tmp_path / "logs").exists()
    assert _children() == before


def test_cli_reports_the_field_and_exits_2(tmp_path):
    text = QUICK.read_text().replace("capture_radius_m = 1.0", "capture_radius_m = -1.0")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    proc = subprocess.run(
        [sys.executable, "-m", "sitl_peg.cli", "run", str(bad), "--log-dir", str(tmp_path / "logs")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "capture_radius_m" in proc.stderr
    assert not (tmp_path / "logs").exists()


def test_connect_needs_one_url_per_vehicle(tmp_path):
    with pytest.raises(MissionLoadError, match="--connect: got 1 URL"):
        run_match(QUICK, connect=["udpin://127.0.0.1:1"], log_dir=tmp_path, quiet=True)


def test_guidance_override_is_checked(tmp_path):
    class WrongRole:
        role = Role.PURSUER

        def decide(self, t_s, own, opponents, teammate_plans):  # pragma: no cover - never called
            raise AssertionError

    with pytest.raises(MissionLoadError, match="does not match the vehicle's role 'evader'"):
        prepare(QUICK, guidance_overrides={"evader": WrongRole()})
    with pytest.raises(MissionLoadError, match="unknown vehicle"):
        prepare(QUICK, guidance_overrides={"nobody": WrongRole()})
    with pytest.raises(MissionLoadError, match="Guidance protocol"):
        prepare(QUICK, guidance_overrides={"evader": object()})


@pytest.mark.parametrize(
    "args, words",
    [
        (["--log-dir", "/proc/no/such/dir"], "--log-dir: cannot create '/proc/no/such/dir'"),
        (["--log-dir", str(QUICK / "sub")], "is not a directory"),
        (["--speed-factor", "1e9", "--clock", "wall"], "--speed-factor: 1e9 is above 1000"),
        (["--speed-factor", "0"], "speed factor must be a positive finite number or 'max'"),
        (["--speed-factor", "fast"], "speed factor must be a positive number or 'max'"),
        (["--connect", "udpin:/x", "udpin://0.0.0.0:14541"], "--connect: 'udpin:/x' is not a MAVSDK connection URL"),
        (["--connect", "udpin://0.0.0.0:99999", "udpin://0.0.0.0:14541"], "is not a MAVSDK connection URL"),
        (["--fleet", "direct", "--clock", "wall"], "the direct fleet always runs in lockstep"),
        (["--clock", "wall", "--speed-factor", "max"], "--speed-factor max needs the lockstep clock"),
        (["--connect", "udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541", "--clock", "lockstep"], "--connect needs --clock wall"),
    ],
)
def test_bad_options_are_refused_at_the_door(tmp_path, args, words):
    before = _children()
    proc = subprocess.run(
        [sys.executable, "-m", "sitl_peg.cli", "run", str(QUICK), "--log-dir", str(tmp_path / "logs"), *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert words in proc.stderr and "Traceback" not in proc.stderr
    assert not list((tmp_path / "logs").glob("*.mcap")) if (tmp_path / "logs").exists() else True
    assert _children() == before
