"""Campaigns: the file schema and its errors, the collector sink, the executors (serial, process pool, a real Dask
LocalCluster on loopback) giving the same table, a failing match isolated, resume after a SIGKILLed run, the report."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_peg.campaign.collect import CampaignCollector
from sitl_peg.campaign.executors import DaskExecutor, ProcessPoolExecutor, SerialExecutor, parse_dask_address
from sitl_peg.campaign.report import Section, fleet_agreement, render_report
from sitl_peg.campaign.results import TIMING_COLUMNS, ResultStore, wilson_interval
from sitl_peg.campaign.runner import run_campaign
from sitl_peg.campaign.spec import CAMPAIGNS_DIR, CampaignError, load_campaign, parse_campaign
from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator.fleet import TruthState
from sitl_peg.orchestrator.sinks import RefereeUpdated, RunStarted, TruthSampled

QUICK = str(MISSIONS_DIR / "quick_one_vs_one.toml")

TINY = f"""
[campaign]
name = "tiny"
record = "results"

[seeds]
report = [3, 4]
held_back = [90]

[[missions]]
name = "quick"
file = "{QUICK}"
overrides = {{ "scoring.time_points_per_game" = 5, "limits.game_time_limit_s" = 1.5 }}

[[variants]]
name = "l0"

[[variants]]
name = "pn"
[variants.pursuer]
kind = "proportional_navigation"
"""


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _deterministic(df: pd.DataFrame) -> pd.DataFrame:
    cols = sorted(c for c in df.columns if c not in TIMING_COLUMNS)
    return df[cols].reset_index(drop=True)


# ----------------------------------------------------------------------------------------------- the file
def test_shipped_campaigns_are_valid() -> None:
    files = sorted(CAMPAIGNS_DIR.glob("*.toml"))
    assert {f.stem for f in files} >= {"thesis_one_vs_one", "tracking_time", "cooperation", "ladder", "sitl_validation"}
    for f in files:
        c = load_campaign(f)
        assert c.resolved and c.report_seeds
        assert not set(c.report_seeds) & set(c.held_back_seeds)
    thesis = load_campaign(CAMPAIGNS_DIR / "thesis_one_vs_one.toml")
    assert len(thesis.report_seeds) >= 30
    m = thesis.resolved[("one_vs_one", "thesis")]
    assert m.rates.compute_latency_s == 0.02
    assert all(v.guidance.params["time_budget_s"] == 10.0 for v in m.vehicles)


def test_variants_replace_or_merge_guidance(tmp_path: Path) -> None:
    c = load_campaign(_write(tmp_path, TINY + '\n[[variants]]\nname = "l2"\n[variants.pursuer]\nlevel_k = 2\n'))
    assert [k.id for k in c.keys()][:3] == ["quick__l0__s3", "quick__pn__s3", "quick__l2__s3"]
    pn = c.resolved[("quick", "pn")]
    assert pn.vehicles[0].guidance.kind == "proportional_navigation"
    assert "time_budget_s" not in pn.vehicles[0].guidance.params  # PN has no budget; the evader's is set
    assert pn.vehicles[1].guidance.params["time_budget_s"] == 10.0
    l2 = c.resolved[("quick", "l2")]
    assert l2.vehicles[0].guidance.params["level_k"] == 2 and l2.vehicles[0].guidance.params["horizon_steps"] == 10
    assert l2.scoring.time_points_per_game == 5
    assert c.mission_for(c.keys()[0]).seed == 3


@pytest.mark.parametrize(
    ("edit", "field", "reason"),
    [
        (('fleet', 'fleet = "gazebo"'), "campaign.fleet", "must be one of"),
        (('colour', 'colour = 1'), "campaign.colour", "unknown key"),
        (('sitlzero', 'fleet = "sitl"'), "campaign.speed_factor", "must be 'max' or a number > 0"),
        (('latency', 'compute_latency_s = -1'), "campaign.compute_latency_s", "must be in"),
    ],
)
def test_campaign_errors_name_file_field_reason(tmp_path: Path, edit: tuple[str, str], field: str, reason: str) -> None:
    text = TINY.replace('name = "tiny"\n', f'name = "tiny"\n{edit[1]}\n' + ('speed_factor = 0\n' if edit[0] == "sitlzero" else ""))
    path = _write(tmp_path, text)
    with pytest.raises(CampaignError) as exc:
        load_campaign(path)
    assert exc.value.source == str(path)
    assert exc.value.field == field
    assert reason in exc.value.reason


def test_variant_guidance_errors_name_the_mission_field(tmp_path: Path) -> None:
    bad = TINY + '\n[[variants]]\nname = "bad"\n[variants.pursuer]\nlevel_k = 7\n'
    with pytest.raises(CampaignError) as exc:
        load_campaign(_write(tmp_path, bad))
    assert exc.value.field.startswith("variants[2] (bad) on missions (quick): vehicles[0].guidance")
    unknown = TINY.replace('[[variants]]\nname = "l0"', '[[variants]]\nname = "l0"\nmissions = ["nope"]')
    with pytest.raises(CampaignError, match=r"variants\[0\]\.missions\[0\]: unknown mission label 'nope'"):
        load_campaign(_write(tmp_path, unknown))
    overlap = TINY.replace("held_back = [90]", "held_back = [4]")
    with pytest.raises(CampaignError, match=r"seeds\.held_back: seeds \[4\] are also report seeds"):
        load_campaign(_write(tmp_path, overlap))
    missing = TINY.replace(QUICK, "no_such_mission.toml")
    with pytest.raises(CampaignError, match=r"missions\[0\]\.file: mission file 'no_such_mission.toml' not found"):
        load_campaign(_write(tmp_path, missing))


def _doc(report: object) -> dict:
    return {
        "campaign": {"name": "p"},
        "seeds": {"report": report},
        "missions": [{"file": QUICK}],
        "variants": [{"name": "v"}],
    }


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(min_value=-3, max_value=40), min_size=1, max_size=8))
def test_seed_lists_property(seeds: list[int]) -> None:
    valid = all(s >= 0 for s in seeds) and len(set(seeds)) == len(seeds)
    if valid:
        c = parse_campaign(_doc(seeds), resolve=False)
        assert c.report_seeds == tuple(seeds)
    else:
        with pytest.raises(CampaignError) as exc:
            parse_campaign(_doc(seeds), resolve=False)
        assert exc.value.field.startswith("seeds.report[")


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=-2, max_value=10_000), st.integers(min_value=-2, max_value=50))
def test_seed_ranges_property(first: int, count: int) -> None:
    doc = _doc({"first": first, "count": count})
    if first >= 0 and count >= 1:
        c = parse_campaign(doc, resolve=False)
        assert c.report_seeds == tuple(range(first, first + count))
    else:
        with pytest.raises(CampaignError) as exc:
            parse_campaign(doc, resolve=False)
        assert exc.value.field in ("seeds.report.first", "seeds.report.count")


# ----------------------------------------------------------------------------------------------- the collector
def test_collector_time_to_first_capture_and_closest_approach() -> None:
    m = load_mission(QUICK).with_overrides(values={"scoring.time_points_per_game": 4, "limits.game_time_limit_s": 1.2})
    ref = m.make_referee()
    sink = CampaignCollector()
    sink.on_run_started(RunStarted("quick", "", {}, 0, 1.0, "direct", "lockstep", "truth", {}, [], m.scoring, m.volume,
                                   {"pursuer": "pursuer", "evader": "evader"}))  # fmt: skip
    sink.on_referee(RefereeUpdated(ref.start_game(10.0), ref.snapshot()))
    evader = np.array([0.0, 0.0, -5.0])
    # Ts = 0.2 s: ticks at 10.2 (3 m), 10.4 (0.8 m: the pursuers' first time-point), 10.6 (0.5 m), 10.8 (2 m)
    for t, d in ((10.2, 3.0), (10.4, 0.8), (10.6, 0.5), (10.8, 2.0)):
        up = ref.update(t, {"pursuer": evader + [d, 0.0, 0.0], "evader": evader})
        sink.on_referee(RefereeUpdated(up, ref.snapshot()))
    (row,) = sink.game_rows()
    assert row["captured"] and math.isclose(row["time_to_first_capture_s"], 0.4)
    assert math.isclose(row["closest_approach_m"], 0.5)
    assert (row["time_points_pursuer"], row["time_points_evader"]) == (2, 2)
    assert row["time_point_share_pursuer"] == 0.5
    summary = sink.match_summary()
    assert math.isclose(summary["time_to_first_capture_s"], 0.4) and summary["games_with_capture"] == 1


def test_collector_least_pursuer_separation_counts_only_while_a_game_is_played() -> None:
    """Two pursuers' truth samples: 0.5 m apart before the game starts (repositioning), then 3.0, 1.2 and 2.0 m
    during it: the game's and the match's least separation is 1.2 m; one pursuer alone gives NaN."""
    m = load_mission(QUICK)
    ref = m.make_referee()
    roles = {"pursuer": "pursuer", "pursuer_2": "pursuer", "evader": "evader"}
    sink = CampaignCollector()
    sink.on_run_started(RunStarted("quick", "", {}, 0, 1.0, "direct", "lockstep", "truth", {}, [], m.scoring, m.volume,
                                   roles))  # fmt: skip

    def at(t: float, name: str, east_m: float) -> None:
        z3 = np.zeros(3)
        sink.on_truth(TruthSampled(name, TruthState(t, np.array([0.0, east_m, -5.0]), z3, np.array([1.0, 0, 0, 0]), z3)))

    at(9.9, "pursuer", 0.0)
    at(9.9, "pursuer_2", 0.5)
    at(9.9, "evader", 0.2)  # the evader's distance to a pursuer is not a pursuer separation
    sink.on_referee(RefereeUpdated(ref.start_game(10.0), ref.snapshot()))
    for t, east in ((10.1, 3.0), (10.2, 1.2), (10.3, 2.0)):
        at(t, "pursuer_2", east)
    (row,) = sink.game_rows()
    assert math.isclose(row["pursuer_separation_min_m"], 1.2)
    assert math.isclose(sink.match_summary()["pursuer_separation_min_m"], 1.2)
    alone = CampaignCollector()
    alone.on_run_started(RunStarted("quick", "", {}, 0, 1.0, "direct", "lockstep", "truth", {}, [], m.scoring, m.volume,
                                    {"pursuer": "pursuer", "evader": "evader"}))  # fmt: skip
    ref2 = m.make_referee()
    alone.on_referee(RefereeUpdated(ref2.start_game(20.0), ref2.snapshot()))
    (row,) = alone.game_rows()
    assert math.isnan(row["pursuer_separation_min_m"])


def test_collector_breach_penalty_points_are_not_captures() -> None:
    m = load_mission(QUICK).with_overrides(values={"breach.rule": "time_points_penalty", "breach.penalty_time_points": 2,
                                                   "scoring.time_points_per_game": 20})  # fmt: skip
    ref = m.make_referee()
    sink = CampaignCollector()
    sink.on_run_started(RunStarted("quick", "", {}, 0, 1.0, "direct", "lockstep", "truth", {}, [], m.scoring, m.volume,
                                   {"pursuer": "pursuer", "evader": "evader"}))  # fmt: skip
    sink.on_referee(RefereeUpdated(ref.start_game(0.0), ref.snapshot()))
    outside = np.array([0.0, 0.0, -1.0])  # above z = -2: the evader is out of the hall, 5 m from the pursuer
    up = ref.update(0.2, {"pursuer": outside + [5.0, 0.0, -3.0], "evader": outside})
    sink.on_referee(RefereeUpdated(up, ref.snapshot()))
    (row,) = sink.game_rows()
    assert row["time_points_pursuer"] == 2 and row["breaches_evader"] == 1
    assert not row["captured"] and math.isnan(row["time_to_first_capture_s"])


# ----------------------------------------------------------------------------------------------- executors
@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("tiny") / "tiny.toml"
    path.write_text(TINY)
    return load_campaign(path)


def test_process_pool_and_dask_give_the_same_table(tiny, tmp_path: Path) -> None:
    serial = run_campaign(tiny, tmp_path / "serial", executor=SerialExecutor(), progress=False)
    assert serial.ran == 4 and serial.errors == 0
    pool = ProcessPoolExecutor(workers=2)
    try:
        run_campaign(tiny, tmp_path / "pool", executor=pool, progress=False)
    finally:
        pool.close()
    dask = DaskExecutor("local:2")
    try:
        assert dask.workers == 2
        run_campaign(tiny, tmp_path / "dask", executor=dask, progress=False)
    finally:
        dask.close()
    tables = {name: ResultStore(tmp_path / name).tables() for name in ("serial", "pool", "dask")}
    m0, g0 = tables["serial"]
    assert len(m0) == 4 and (m0["status"] == "ok").all() and len(g0) >= 4
    for name in ("pool", "dask"):
        m, g = tables[name]
        pd.testing.assert_frame_equal(_deterministic(m), _deterministic(m0))
        pd.testing.assert_frame_equal(_deterministic(g), _deterministic(g0))
    on_disk = pd.read_parquet(tmp_path / "dask" / "matches.parquet")
    pd.testing.assert_frame_equal(_deterministic(on_disk), _deterministic(m0))
    summary = json.loads((tmp_path / "pool" / "summary.json").read_text())
    assert {g["variant"] for g in summary["groups"]} == {"l0", "pn"}


def test_a_failing_match_is_recorded_and_the_campaign_goes_on(tiny, tmp_path: Path) -> None:
    run = run_campaign(tiny, tmp_path / "out", executor=SerialExecutor(), progress=False,
                       inject_errors={"quick__pn__s3": "rehearsed failure"})  # fmt: skip
    assert run.ran == 4 and run.errors == 1
    matches, _ = ResultStore(tmp_path / "out").tables()
    failed = matches[matches["status"] == "error"]
    assert failed["match_id"].tolist() == ["quick__pn__s3"]
    assert "RuntimeError: rehearsed failure" in failed["error"].iloc[0]
    assert (matches[matches["match_id"] != "quick__pn__s3"]["status"] == "ok").all()
    # the failure is a finished match: a resume skips it unless asked to retry
    again = run_campaign(tiny, tmp_path / "out", resume=True, executor=SerialExecutor(), progress=False)
    assert again.ran == 0 and again.skipped == 4
    retried = run_campaign(tiny, tmp_path / "out", resume=True, retry_errors=True, executor=SerialExecutor(), progress=False)
    assert retried.ran == 1 and retried.errors == 0
    with pytest.raises(CampaignError, match="--resume"):
        run_campaign(tiny, tmp_path / "out", executor=SerialExecutor(), progress=False)


def test_an_interrupt_right_after_a_save_still_counts_that_match(tiny, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C (or SIGTERM) landing after a match's record is on disk but before the runner counted it: the run's
    record still says one match ran (the count is read back from the store; SIGTERM hit exactly there once)."""
    save = ResultStore.save

    def save_then_interrupt(self: ResultStore, record: dict) -> Path:
        save(self, record)
        raise KeyboardInterrupt

    monkeypatch.setattr(ResultStore, "save", save_then_interrupt)
    run = run_campaign(tiny, tmp_path / "out", executor=SerialExecutor(), progress=False)
    store = ResultStore(tmp_path / "out")
    assert run.interrupted and run.ran == len(store.finished()) == 1 and run.errors == 0
    assert store.runs()[-1]["ran"] == 1


def _wait_for_a_finished_match(store: ResultStore, proc: subprocess.Popen[bytes], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not store.finished() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)


def test_resume_after_a_killed_campaign(tmp_path: Path) -> None:
    text = TINY.replace("report = [3, 4]", "report = [1, 2, 3, 4]")
    path = _write(tmp_path, text)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sitl_peg.cli", "campaign", str(path), "--out", str(out), "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    store = ResultStore(out)
    try:
        _wait_for_a_finished_match(store, proc)
        assert store.finished(), "no match finished before the deadline"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its pool workers, mid-match
        proc.wait(timeout=30)
    before = {p.name: p.read_bytes() for p in store.matches_dir.glob("*.json")}
    assert 1 <= len(before) < 8
    done = subprocess.run(cmd + ["--resume", "--report"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (out / "report" / "report.html").is_file() and (out / "report" / "report.md").is_file()
    after = {p.name: p.read_bytes() for p in store.matches_dir.glob("*.json")}
    assert len(after) == 8
    assert all(after[name] == data for name, data in before.items())  # finished matches were not run again
    matches = pd.read_parquet(out / "matches.parquet")
    assert sorted(matches["match_id"]) == sorted(k.id for k in load_campaign(path).keys())
    runs = store.runs()
    assert runs[-1]["skipped"] == len(before) and runs[-1]["ran"] == 8 - len(before)


def test_sigterm_stops_a_campaign_cleanly(tmp_path: Path) -> None:
    text = TINY.replace("report = [3, 4]", "report = [1, 2, 3, 4]")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sitl_peg.cli", "campaign", str(_write(tmp_path, text)), "--out", str(out),
           "--workers", "1", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    store = ResultStore(out)
    try:
        _wait_for_a_finished_match(store, proc)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) in (130, 0)  # 0 only if every match had finished by then
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    run = store.runs()[-1]
    assert run["ran"] == len(store.finished()) >= 1
    assert (out / "matches.parquet").is_file()


def test_cli_check_lists_the_matches(tmp_path: Path) -> None:
    from sitl_peg.cli import main

    assert main(["campaign", "check", str(_write(tmp_path, TINY))]) == 0
    assert main(["campaign", "check", str(_write(tmp_path, TINY.replace('name = "tiny"', 'name = "a b"')))]) == 2


def test_dask_address_parsing() -> None:
    assert parse_dask_address("local") == ("local", None)
    assert parse_dask_address("local:3") == ("local", 3)
    assert parse_dask_address("tcp://127.0.0.1:8786") == ("tcp://127.0.0.1:8786", None)
    for bad in ("local:0", "local:x", "scheduler:8786"):
        with pytest.raises(ValueError):
            parse_dask_address(bad)


# ----------------------------------------------------------------------------------------------- the report
def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.2775, abs_tol=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert math.isclose(lo, 0.2366, abs_tol=1e-4) and math.isclose(hi, 0.7634, abs_tol=1e-4)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def _synthetic(fleet: str, shift: float = 0.0) -> Section:
    rng = np.random.default_rng(1)
    games, matches = [], []
    for variant in ("a", "b"):
        for seed in range(6):
            captured = bool(rng.random() < 0.5)
            g = {
                "mission": "m", "variant": variant, "seed": seed, "fleet": fleet, "game": 1, "game_winner": "evader",
                "captured": captured, "time_to_first_capture_s": 3.0 + seed if captured else math.nan,
                "time_point_share_pursuer": 0.1 * captured + shift, "closest_approach_m": 1.5 - 0.2 * seed,
                "game_duration_s": 10.0, "decisions_pursuer": 100, "decisions_evader": 100,
                "solve_s_total_pursuer": 0.5, "solve_s_total_evader": 0.9, "solve_ms_p50_pursuer": 4.0 + seed,
            }  # fmt: skip
            games.append(g)
            matches.append({
                "match_id": f"m__{variant}__s{seed}", "mission": "m", "variant": variant, "seed": seed,
                "fleet": fleet, "status": "error" if seed == 5 and variant == "b" else "ok", "error": "",
                "winner": "pursuer" if seed % 3 == 0 else "evader", "breaches_pursuer": 0, "breaches_evader": 1,
                "solve_ms_p50_pursuer": 4.0, "solve_ms_p99_pursuer": 9.0, "solve_ms_p50_evader": 6.0,
                "fallbacks_pursuer": 0, "wall_duration_s": 2.0, "sim_duration_s": 20.0,
            })  # fmt: skip
    runs = [{"started_utc": "2026-01-01T00:00:00+00:00", "command_line": ["sitl-peg", "campaign", "x.toml"],
             "executor": "pool", "workers": 2, "ran": 12, "wall_s": 30.0, "software_versions": {"numpy": "2"}}]  # fmt: skip
    return Section(f"synthetic_{fleet}", pd.DataFrame(matches), pd.DataFrame(games), "Which is better?", "", runs,
                   '[campaign]\nname = "x"\n')  # fmt: skip


def test_report_is_self_contained(tmp_path: Path) -> None:
    paths = render_report([_synthetic("direct")], tmp_path / "rep", command_line=["sitl-peg", "campaign", "report", "d"])
    page = paths["html"].read_text()
    assert page.count("data:image/png;base64,") == 5 and "<img" in page and "src=\"figures" not in page
    md = paths["markdown"].read_text()
    assert "| mission | variant | matches |" in md and "Which is better?" in md
    assert "sitl-peg campaign x.toml" in md and "numpy 2" in md and "Failed matches" in md
    assert len(list((tmp_path / "rep" / "figures").glob("*.png"))) == 5
    for ref in (line.split("](")[1].rstrip(")") for line in md.splitlines() if line.startswith("![")):
        assert (tmp_path / "rep" / ref).is_file()


def test_fleet_agreement_table() -> None:
    rows = fleet_agreement([_synthetic("direct"), _synthetic("sitl", shift=0.3)])
    assert rows is not None
    _head, body = rows
    share = [r for r in body if r[3] == "time_point_share_pursuer"]
    assert share and all(r[-1] == "NO" for r in share)  # 0.3 apart, tolerance 0.1
    capture = [r for r in body if r[3] == "capture_rate"]
    assert all(r[-1] == "yes" for r in capture)
    assert fleet_agreement([_synthetic("direct")]) is None
