"""Mission files: shipped missions load, every kind of wrong file is rejected naming the field, start
positions respect the volume and separations and are seed-deterministic."""

from __future__ import annotations

import copy
import itertools
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl_peg.game import Referee, ScoringRules
from sitl_peg.guidance.base import Role
from sitl_peg.mission import (
    MISSIONS_DIR,
    Mission,
    MissionError,
    dumps_toml,
    load_mission,
    parse_mission,
    sample_initial_positions,
)

THESIS = ["one_vs_one", "two_vs_one", "three_vs_one"]
SHIPPED = [*THESIS, "quick_one_vs_one", *(f"{n}_agile_evader" for n in THESIS)]
ONE = MISSIONS_DIR / "one_vs_one.toml"
MISSIONS = {
    n: load_mission(MISSIONS_DIR / f"{n}.toml", check_guidance=False) for n in ("one_vs_one", "two_vs_one", "three_vs_one")
}


def base_dict() -> dict[str, Any]:
    return tomllib.loads(ONE.read_text())


def parse(d: dict[str, Any]) -> Mission:
    return parse_mission(d, source="test.toml", base_dir=MISSIONS_DIR, check_guidance=False)


def expect_field(d: dict[str, Any], field: str, reason: str = "") -> MissionError:
    with pytest.raises(MissionError) as info:
        parse(d)
    err = info.value
    assert err.field == field, f"expected field {field!r}, got {err.field!r}: {err}"
    assert str(err).startswith("test.toml: ") and field in str(err)
    if reason:
        assert reason in err.reason
    return err


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_missions_load_and_round_trip(name: str) -> None:
    m = load_mission(MISSIONS_DIR / f"{name}.toml")  # also builds every guidance through the factory
    assert m.name == name
    assert sum(v.role is Role.EVADER for v in m.vehicles) == 1 and len(m.pursuers) >= 1
    assert all(v.airframe_path.is_file() and v.airframe is not None for v in m.vehicles)
    assert isinstance(m.make_referee(), Referee)
    again = parse_mission(tomllib.loads(m.to_toml()), source="rt", base_dir=m.base_dir)
    assert again == m


@pytest.mark.parametrize("name", THESIS)
def test_thesis_missions_fly_one_airframe_class_and_their_variants_the_agile_evader(name: str) -> None:
    base = load_mission(MISSIONS_DIR / f"{name}.toml", check_guidance=False)
    variant = load_mission(MISSIONS_DIR / f"{name}_agile_evader.toml", check_guidance=False)
    assert {v.airframe.name for v in base.vehicles} == {"x500"}
    assert [v.airframe.name for v in variant.vehicles if v.role is Role.EVADER] == ["agile_evader"]
    assert variant.source_text is None  # logs store the resolved mission
    same = variant.with_overrides(values={f"vehicles[{len(base.vehicles) - 1}].airframe": "x500.toml"})
    assert (same.volume, same.scoring, same.seed) == (base.volume, base.scoring, base.seed)
    assert [v.guidance for v in same.vehicles] == [v.guidance for v in base.vehicles]


def _variant(tmp_path: Path, text: str, name: str = "variant.toml") -> Path:
    (tmp_path / "base.toml").write_text(ONE.read_text())
    f = tmp_path / name
    f.write_text(text)
    return f


def test_a_variant_mission_sets_its_own_mission_keys_and_field_paths(tmp_path: Path) -> None:
    f = _variant(tmp_path, '[mission]\nbased_on = "base.toml"\nname = "v"\nseed = 5\n'
                           '[overrides]\n"scoring.time_points_per_game" = 90\n"vehicles[0].guidance.level_k" = 0\n')
    m = load_mission(f)
    assert (m.name, m.seed, m.scoring.time_points_per_game, m.vehicles[0].guidance.params["level_k"]) == ("v", 5, 90, 0)
    assert m.description == load_mission(ONE).description


@pytest.mark.parametrize(
    "text, field, reason",
    [
        ('[mission]\nbased_on = "missing.toml"\nname = "v"\n', "mission.based_on", "not found"),
        ('[mission]\nbased_on = "variant.toml"\nname = "v"\n', "mission.based_on", "leads back to itself"),
        ('[mission]\nbased_on = "base.toml"\nname = "v"\n[scoring]\ncapture_radius_m = 2.0\n', "scoring", "only [mission] and [overrides]"),
        ('[mission]\nbased_on = "base.toml"\nname = "v"\n[overrides]\n"mission.seed" = 3\n', "overrides.mission.seed", "[mission] table"),
        ('[mission]\nbased_on = "base.toml"\nname = "v"\n[overrides]\n"vehicles[9].airframe" = "x.toml"\n', "vehicles[9].airframe", "out of range"),
        ('[mission]\nbased_on = 3\nname = "v"\n', "mission.based_on", "mission file name"),
    ],
)
def test_a_wrong_variant_mission_names_the_field(tmp_path: Path, text: str, field: str, reason: str) -> None:
    with pytest.raises(MissionError) as ei:
        load_mission(_variant(tmp_path, text))
    assert ei.value.field == field and reason in ei.value.reason, ei.value


def test_thesis_mission_has_thesis_rules() -> None:
    m = load_mission(ONE)
    r = m.scoring
    assert (r.time_points_per_game, r.set_win_lead, r.set_win_games, r.sets_per_match, r.sets_to_win_match) == (
        100, 2, 3, 5, 3,
    )
    assert r.capture_radius_m == 1.0
    assert m.volume.size_m.tolist() == [20.0, 20.0, 10.0]
    assert [v.airframe_path.name for v in m.vehicles] == ["x500.toml", "x500.toml"]  # one vehicle model, as the thesis


def test_multi_pursuer_missions_keep_starts_apart_beyond_keepout() -> None:
    for name in ("two_vs_one", "three_vs_one"):
        m = load_mission(MISSIONS_DIR / f"{name}.toml")
        for p in m.pursuers:
            sep = p.guidance.params["keepout_separation_m"]
            assert m.initial_conditions.min_separation_m > sep


def test_quick_mission_is_short() -> None:
    m = load_mission(MISSIONS_DIR / "quick_one_vs_one.toml")
    r = m.scoring
    longest_game_s = (2 * r.time_points_per_game - 1) * r.time_point_period_s
    assert r.sets_per_match == 1 and r.set_win_games == 1 and longest_game_s < 5.0
    assert m.scoring.game_time_limit_s is not None and m.scoring.match_time_limit_s is not None
    assert m.scoring.match_time_limit_s <= 60.0


# ----- specific wrong inputs -----------------------------------------------------------------------
def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="not found"):
        load_mission(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission\nname = 1")
    with pytest.raises(MissionError, match="not valid TOML") as info:
        load_mission(bad)
    assert str(bad) in str(info.value)


def test_defaults_fill_optional_tables() -> None:
    d = base_dict()
    for table in ("rates", "limits", "initial_conditions", "breach"):
        del d[table]
    m = parse(d)
    assert (m.rates.control_hz, m.rates.setpoint_hz) == (10.0, 50.0)
    assert (m.rates.telemetry_hz, m.rates.setpoint_mode) == (50.0, "position_velocity_acceleration")
    assert m.scoring.game_time_limit_s is None and m.scoring.breach_rule.value == "game_point_to_opponent"


@pytest.mark.parametrize(
    "path, value, field, reason",
    [
        ("volume.max_ned_m", [10.0, -10.0, -2.0], "volume.max_ned_m", "must exceed"),
        ("volume.max_ned_m", [10.0, 10.0, 1.0], "volume.max_ned_m", "below home"),
        ("volume.min_ned_m", [0.0, 0.0], "volume.min_ned_m", "3 numbers"),
        ("volume.min_ned_m", [0.0, "a", 0.0], "volume.min_ned_m[1]", "finite"),
        ("scoring.sets_to_win_match", 2, "scoring.sets_to_win_match", "majority"),
        ("scoring.time_points_per_game", 0, "scoring.time_points_per_game", ">= 1"),
        ("scoring.after_match_decided", "later", "scoring.after_match_decided", "one of"),
        ("breach.rule", "time_points_penalty", "breach.penalty_time_points", ">= 1"),
        ("breach.rule", "explode", "breach.rule", "one of"),
        ("breach.rearm_margin_m", 6.0, "breach.rearm_margin_m", "no room"),
        ("rates.setpoint_hz", 5.0, "rates.setpoint_hz", "control_hz"),
        ("rates.control_hz", 0.0, "rates.control_hz", "> 0"),
        ("rates.setpoint_mode", "velocity", "rates.setpoint_mode", "one of 'position_velocity_acceleration'"),
        ("rates.setpoint_mode", 3, "rates.setpoint_mode", "must be a string"),
        ("rates.telemetry_hz", -20.0, "rates.telemetry_hz", "> 0"),
        ("limits.game_time_limit_s", 0.01, "limits.game_time_limit_s", "time-point period"),
        ("limits.game_time_limit_s", 30.0, "limits.game_time_limit_s", "can never be reached"),
        ("limits.takeoff_timeout_s", 0.0, "limits.takeoff_timeout_s", "> 0"),
        ("limits.takeoff_timeout", 5.0, "limits.takeoff_timeout", "unknown key"),
        ("rates.compute_latency_s", "fast", "rates.compute_latency_s", "must be a number"),
        ("rates.compute_latency_s", -0.1, "rates.compute_latency_s", ">= 0"),
        ("scoring.capture_radius", 1.0, "scoring.capture_radius", "unknown key"),
        ("home.lat_deg", 91.0, "home.lat_deg", "<= 90"),
        ("mission.name", "bad name/x", "mission.name", "letters"),
        ("mission.name", "trailing_newline\n", "mission.name", "letters"),
        ("mission.seed", -1, "mission.seed", ">= 0"),
        ("initial_conditions.margin_m", 5.0, "initial_conditions.margin_m", "no room"),
        ("initial_conditions.min_pursuer_evader_distance_m", 40.0, "initial_conditions.min_pursuer_evader_distance_m", "longest"),
        ("initial_conditions.resample", "per_day", "initial_conditions.resample", "one of"),
    ],
)
def test_bad_values_name_the_field(path: str, value: Any, field: str, reason: str) -> None:
    d = base_dict()
    table, key = path.split(".")
    d[table][key] = value
    expect_field(d, field, reason)


@pytest.mark.parametrize("mode", ["position_velocity_acceleration", "acceleration", "attitude"])
def test_setpoint_mode_is_read_and_survives_overrides_and_toml(mode: str) -> None:
    d = base_dict()
    d["rates"]["setpoint_mode"] = mode
    m = parse(d)
    assert m.rates.setpoint_mode == mode
    again = parse_mission(tomllib.loads(m.to_toml()), source="again.toml", base_dir=MISSIONS_DIR, check_guidance=False)
    assert again.rates == m.rates
    other = "attitude" if mode != "attitude" else "acceleration"
    assert m.with_overrides(values={"rates.setpoint_mode": other}).rates.setpoint_mode == other


def test_impossible_start_distribution_is_rejected() -> None:
    d = base_dict()
    d["initial_conditions"].update(min_separation_m=12.0, margin_m=3.0, max_attempts=2000)
    d["vehicles"] = d["vehicles"] + [
        {**copy.deepcopy(d["vehicles"][0]), "name": f"p{i}"} for i in range(3)
    ]
    expect_field(d, "initial_conditions", "could not place 5 vehicles")


def test_vehicle_set_errors() -> None:
    d = base_dict()
    d["vehicles"][1]["name"] = "pursuer"
    expect_field(d, "vehicles[1].name", "duplicate")
    d = base_dict()
    d["vehicles"][0]["role"] = "evader"
    expect_field(d, "vehicles", "exactly one evader")
    d = base_dict()
    d["vehicles"] = [d["vehicles"][1]]
    expect_field(d, "vehicles", "at least one pursuer")
    d = base_dict()
    d["vehicles"] = []
    expect_field(d, "vehicles", "non-empty")
    d = base_dict()
    d["vehicles"][1]["role"] = "bystander"
    expect_field(d, "vehicles[1].role", "one of")
    d = base_dict()
    d["vehicles"][1]["guidance"]["weights"] = [1.0, float("nan")]
    expect_field(d, "vehicles[1].guidance.weights[1]", "finite")


def test_airframe_files_missing_or_broken(tmp_path: Path) -> None:
    d = base_dict()
    d["vehicles"][0]["airframe"] = "no_such_frame.toml"
    expect_field(d, "vehicles[0].airframe", "not found")
    broken = tmp_path / "broken.toml"
    x500 = (MISSIONS_DIR.parent / "vehicle_models" / "x500.toml").read_text()
    broken.write_text(x500.replace("mass_kg = 2.0", "mass_kg = -2.0"))
    d = base_dict()
    d["vehicles"][0]["airframe"] = str(broken)
    err = expect_field(d, "vehicles[0].airframe")
    assert "mass" in err.reason and str(broken) in err.reason


def test_airframe_relative_to_mission_file_first(tmp_path: Path) -> None:
    frame = (MISSIONS_DIR.parent / "vehicle_models" / "x500.toml").read_text()
    (tmp_path / "x500.toml").write_text(frame)
    (tmp_path / "m.toml").write_text((MISSIONS_DIR / "quick_one_vs_one.toml").read_text())
    m = load_mission(tmp_path / "m.toml", check_guidance=False)
    assert m.vehicles[0].airframe_path == (tmp_path / "x500.toml").resolve()
    assert m.vehicles[1].airframe_path == (MISSIONS_DIR.parent / "vehicle_models" / "agile_evader.toml").resolve()


def test_guidance_parameters_checked_by_the_factory_at_load(tmp_path: Path) -> None:
    pytest.importorskip("sitl_peg.guidance", reason="guidance package missing").build_guidance  # noqa: B018
    m = load_mission(ONE)
    with pytest.raises(MissionError) as info:
        m.with_overrides(values={"vehicles[1].guidance.level_k": -1})
    assert info.value.field == "vehicles[1].guidance.level_k"
    with pytest.raises(MissionError) as info:
        m.with_overrides(values={"vehicles[0].guidance.horizon_stepz": 10})
    assert info.value.field == "vehicles[0].guidance.horizon_stepz" and "unknown" in info.value.reason
    with pytest.raises(MissionError) as info:
        m.with_overrides(values={"vehicles[0].guidance.kind": "teleport"})
    assert info.value.field == "vehicles[0].guidance.kind"


# ----- hypothesis-mutated missions -------------------------------------------------------------------
def _leaf_paths(d: dict[str, Any]) -> list[tuple[Any, ...]]:
    """Paths of the schema's own fields (guidance parameters are the factory's business)."""
    out: list[tuple[Any, ...]] = []
    for table, content in d.items():
        if table == "vehicles":
            for i in range(len(content)):
                out += [("vehicles", i, k) for k in ("name", "role", "airframe")]
                out.append(("vehicles", i, "guidance", "kind"))
        else:
            out += [(table, k) for k in content]
    return out


def _field_name(path: tuple[Any, ...]) -> str:
    s = ""
    for part in path:
        s += f"[{part}]" if isinstance(part, int) else (f".{part}" if s else part)
    return s


def _get_parent(d: Any, path: tuple[Any, ...]) -> Any:
    for part in path[:-1]:
        d = d[part]
    return d


BASE = base_dict()
REQUIRED = {
    ("mission", "name"), ("mission", "seed"), ("home", "lat_deg"), ("home", "lon_deg"), ("home", "alt_m_amsl"),
    ("volume", "min_ned_m"), ("volume", "max_ned_m"), ("scoring", "time_point_period_s"),
    ("scoring", "capture_radius_m"), ("scoring", "time_points_per_game"),
}
LEAVES = _leaf_paths(BASE)
WRONG_TYPES: list[Any] = ["text", True, [1, 2], {"a": 1}, 1.5]


def _wrong_value_for(v: Any) -> list[Any]:
    """Values of a type the field cannot take."""
    if isinstance(v, bool):
        return ["yes", 1.5]
    if isinstance(v, int):
        return ["text", True, 1.5, [1]]
    if isinstance(v, float):
        return ["text", True, [1.0], float("nan"), float("inf")]
    if isinstance(v, str):
        return [3, True, 2.5, ["a"]]
    if isinstance(v, list):
        return ["text", 3, [1.0, 2.0], [1.0, 2.0, 3.0, 4.0]]
    return ["text"]


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_mutated_missions_are_rejected_naming_the_field(data: st.DataObject) -> None:
    d = copy.deepcopy(BASE)
    kind = data.draw(st.sampled_from(["delete", "unknown_key", "wrong_type", "unknown_table"]), label="kind")
    if kind == "delete":
        candidates = [p for p in LEAVES if p[:1] == ("vehicles",) or p in REQUIRED]
        path = data.draw(st.sampled_from(candidates), label="path")
        parent = _get_parent(d, path)
        del parent[path[-1]]
        expect_field(d, _field_name(path), "missing")
    elif kind == "unknown_key":
        tables: list[tuple[Any, ...]] = [(t,) for t in BASE if t != "vehicles"] + [("vehicles", 0), ("vehicles", 1)]
        where = data.draw(st.sampled_from(tables), label="table")
        key = data.draw(st.from_regex(r"[a-z][a-z_]{0,8}x", fullmatch=True), label="key")
        target = _get_parent(d, where + ("",))  # the table at ``where``
        if key in target:
            return
        target[key] = 1.0
        expect_field(d, _field_name(where + (key,)), "unknown key")
    elif kind == "unknown_table":
        d["extras"] = {"a": 1}
        expect_field(d, "extras", "unknown key")
    else:
        path = data.draw(st.sampled_from(LEAVES), label="path")
        parent = _get_parent(d, path)
        wrong = data.draw(st.sampled_from(_wrong_value_for(parent[path[-1]])), label="value")
        parent[path[-1]] = wrong
        with pytest.raises(MissionError) as info:
            parse(d)
        # the error names the field itself, or one element of it (vectors)
        assert info.value.field.startswith(_field_name(path)), (info.value.field, _field_name(path), str(info.value))


# ----- start positions -------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    set_index=st.integers(0, 20),
    name=st.sampled_from(["two_vs_one", "three_vs_one", "one_vs_one"]),
)
def test_sampling_respects_margin_and_separations_and_is_deterministic(seed: int, set_index: int, name: str) -> None:
    m = MISSIONS[name]
    ic = m.initial_conditions
    pos = sample_initial_positions(m, set_index, seed=seed)
    assert list(pos) == [v.name for v in m.vehicles]
    for p in pos.values():
        assert m.volume.contains(p, margin_m=ic.margin_m - 1e-12)
    for a, b in itertools.combinations(m.vehicles, 2):
        d = float(np.linalg.norm(pos[a.name] - pos[b.name]))
        assert d >= ic.min_separation_m
        if a.role is not b.role:
            assert d >= ic.min_pursuer_evader_distance_m
    again = sample_initial_positions(m, set_index, seed=seed)
    assert all(np.array_equal(pos[k], again[k]) for k in pos)
    other = sample_initial_positions(m, set_index + 1, seed=seed)
    assert any(not np.array_equal(pos[k], other[k]) for k in pos)


def test_per_set_and_per_game_resampling() -> None:
    m = MISSIONS["one_vs_one"]
    a, b = sample_initial_positions(m, 2, 0), sample_initial_positions(m, 2, 3)
    assert all(np.array_equal(a[k], b[k]) for k in a)  # per_set: every game of a set restarts the same
    g = m.with_overrides(values={"initial_conditions.resample": "per_game"})
    a, b = sample_initial_positions(g, 2, 0), sample_initial_positions(g, 2, 3)
    assert any(not np.array_equal(a[k], b[k]) for k in a)
    rng_a = sample_initial_positions(m, 0, rng=np.random.default_rng(5))
    rng_b = sample_initial_positions(m, 0, rng=np.random.default_rng(5))
    assert all(np.array_equal(rng_a[k], rng_b[k]) for k in rng_a)
    with pytest.raises(ValueError, match="set_index"):
        sample_initial_positions(m, -1)
    with pytest.raises(ValueError, match="seed"):
        sample_initial_positions(m, 0, seed=-3)


def test_sampling_gives_up_with_a_clear_error_after_max_attempts() -> None:
    m = MISSIONS["one_vs_one"]
    tight = m.with_overrides(
        values={"initial_conditions.min_pursuer_evader_distance_m": 21.0, "initial_conditions.max_attempts": 100_000}
    )
    # the mission loads (placeable at its seed); with 1 attempt most seeds fail, clearly
    one_try = tight.initial_conditions.__class__(**{**tight.initial_conditions.__dict__, "max_attempts": 1})
    fragile = Mission(**{**tight.__dict__, "initial_conditions": one_try})
    failures = 0
    for seed in range(30):
        try:
            sample_initial_positions(fragile, 0, seed=seed)
        except MissionError as exc:
            failures += 1
            assert exc.field == "initial_conditions" and "1 attempts" in exc.reason
    assert failures > 0


# ----- overrides and the TOML writer ---------------------------------------------------------------
def test_with_overrides_revalidates_and_changes_seed() -> None:
    m = MISSIONS["one_vs_one"]
    s = m.with_overrides(seed=99, values={"scoring.time_points_per_game": 10, "limits.game_time_limit_s": 1.5})
    assert s.seed == 99 and s.scoring.time_points_per_game == 10 and m.seed == 2022
    before, after = sample_initial_positions(m, 0), sample_initial_positions(s, 0)
    assert any(not np.array_equal(before[k], after[k]) for k in before)
    assert isinstance(s.scoring, ScoringRules)
    with pytest.raises(MissionError) as info:
        m.with_overrides(values={"scoring.capture_radius_m": -1.0})
    assert info.value.field == "scoring.capture_radius_m"
    with pytest.raises(MissionError, match="out of range"):
        m.with_overrides(values={"vehicles[5].name": "x"})
    with pytest.raises(MissionError) as info:
        m.with_overrides(values={"scoring.nonsense": 1})
    assert info.value.field == "scoring.nonsense"


toml_keys = st.from_regex(r"[a-z][a-z0-9_]{0,6}", fullmatch=True) | st.text(min_size=1, max_size=5)
toml_scalars = (
    st.booleans()
    | st.integers(-(2**62), 2**62)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12)
    | st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=4)
)
toml_tables = st.recursive(
    st.dictionaries(toml_keys, toml_scalars, max_size=4),
    lambda children: st.dictionaries(toml_keys, toml_scalars | children | st.lists(children, min_size=1, max_size=2), max_size=4),
    max_leaves=12,
)


@settings(max_examples=100, deadline=None)
@given(doc=toml_tables)
def test_toml_writer_round_trips(doc: dict[str, Any]) -> None:
    assert tomllib.loads(dumps_toml(doc)) == doc


def test_missions_pickle_and_hash_for_worker_processes() -> None:
    import pickle

    for m in MISSIONS.values():
        back = pickle.loads(pickle.dumps(m))
        assert back == m and hash(back) == hash(m)
        assert back.vehicles[0].guidance.params == m.vehicles[0].guidance.params
        with pytest.raises(TypeError):
            back.vehicles[0].guidance.params["level_k"] = 3  # type: ignore[index]


def test_nested_guidance_params_are_frozen_and_thaw_back_to_toml_shapes() -> None:
    d = base_dict()
    d["vehicles"][0]["guidance"]["waypoints_ned_m"] = [[0.0, 1.0, -5.0], [2.0, 3.0, -6.0]]
    d["vehicles"][0]["guidance"]["gains"] = {"kp": 1.5, "kd": [0.1, 0.2]}
    spec = parse(d).vehicles[0].guidance
    assert spec.params["waypoints_ned_m"] == ((0.0, 1.0, -5.0), (2.0, 3.0, -6.0))
    plain = spec.params_dict()
    assert plain["waypoints_ned_m"] == d["vehicles"][0]["guidance"]["waypoints_ned_m"]
    assert plain["gains"] == {"kp": 1.5, "kd": [0.1, 0.2]} and isinstance(plain["gains"]["kd"], list)
