"""Log export and third-party readability: the MCAP read by the official Foxglove classes and by Rerun's checker,
per-channel sequence numbers, tables for pandas (CSV/Parquet) and ULog read back with pyulog."""

from __future__ import annotations

import importlib
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from pyulog import ULog
from pyulog.px4 import PX4ULog

from sitl_peg.airframe import load_airframe
from sitl_peg.autopilot.params import ParamTable, airframe_seeds
from sitl_peg.link.geo import GeoPoint, ned_to_global
from sitl_peg.recorder import RunRecorder
from sitl_peg.recorder.check import check_log
from sitl_peg.recorder.cli import main as log_main
from sitl_peg.recorder.export import ExportError
from sitl_peg.recorder.reader import FlightLog
from sitl_peg.recorder.synthetic import run_synthetic_match
from sitl_peg.replay.screenshot import rerun_executable
from sitl_peg.rotations import euler_zyx_to_quat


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


# ---------------------------------------------------------------------------------------------------- fixtures
EPOCH_NS = 1_796_000_000_000_000_000
HOME = GeoPoint(47.397742, 8.545594, 488.0)
MISSION_WITH_HOME = f"""[mission]
name = "export_check"

[home]
lat_deg = {HOME.latitude_deg}
lon_deg = {HOME.longitude_deg}
alt_m_amsl = {HOME.altitude_amsl_m}
"""
X500 = Path(__file__).resolve().parents[1] / "vehicle_models" / "x500.toml"
STATUS = [  # t_s, mode, armed, in_air
    (0.0, "UNKNOWN", False, False),
    (0.5, "TAKEOFF", True, False),
    (0.7, "TAKEOFF", True, True),
    (1.0, "OFFBOARD", True, True),
    (1.9, "LAND", True, True),
]


def _q(k: int) -> tuple[float, ...]:
    """A tilted, turning attitude (w, x, y, z) at step k."""
    return tuple(euler_zyx_to_quat(0.2 - 0.004 * k, -0.1 + 0.003 * k, 0.05 * k - 2.0))


@pytest.fixture(scope="module")
def log_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A hand-written log with known values: a home, a full airframe, mode/arming changes, attitude setpoints,
    events of every level, and a second vehicle whose events must stay out of uav's ULog."""
    path = tmp_path_factory.mktemp("export") / "home.mcap"
    with RunRecorder(path, wall_epoch_ns=EPOCH_NS) as rec:
        rec.write_run_info(
            mission_name="export_check",
            mission_toml=MISSION_WITH_HOME,
            airframes={"uav": X500.read_text(), "other": 'name = "x500"\n'},
            seed=7,
            speed_factor=2.0,
            software_versions={"sitl-peg": "9.8.7", "python": "3.11.9"},
            command_line=["sitl-peg", "run", "export_check.toml"],
        )
        status = iter(STATUS)
        pending = next(status)
        for k in range(100):
            t = k * 0.02
            while pending is not None and pending[0] <= t:
                rec.vehicle_status(pending[0], "uav", pending[1], pending[2], pending[3], True)
                pending = next(status, None)
            p = (1.0 + 0.5 * t, -2.0 + 0.1 * k, -3.0 - 0.25 * t)
            v = (0.5, 5.0, -0.25)
            q = _q(k)
            rec.vehicle_truth(t, "uav", p, v, q, (0.01 * k, -0.02 * k, 0.05))
            rec.vehicle_telemetry(t, "uav", (p[0] - 0.01, p[1], p[2]), v, q)
            rec.setpoint(t, "uav", "position_velocity_acceleration", p, v, (0.1, 0.2, 0.3), 0.05 * k)
            if k % 10 == 5:
                rec.setpoint(t, "uav", "attitude", attitude_q_wxyz=q, thrust_normalised=0.6)
        rec.vehicle_truth(0.3, "other", (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        rec.event(0.2, "debug detail", "debug", "uav")
        rec.event(0.4, "other vehicle's own event", "info", "other")
        rec.event(0.6, "solver trouble", "error", "uav")
        rec.event(0.8, "score: capture", "info", "referee")
        rec.event(1.2, "run cannot go on", "fatal", "orchestrator")
        rec.close({"reason": "export test"})
    return path


def _cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    code = log_main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def _cut(path: Path, tmp: Path, fraction: float = 0.5) -> Path:
    cut = tmp / f"cut_{path.name}"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * fraction)])
    return cut


# ---------------------------------------------------------------------------------------------------- tables
def test_read_tables_mirror_the_log(log_2v1: Path) -> None:
    from sitl_peg.recorder import read_table, read_tables  # the public entry point

    tables = read_tables(log_2v1)
    fl = FlightLog(log_2v1)
    for topic, n in fl.topics().items():
        df = tables[topic]
        assert len(df) == n, topic
        assert list(df.columns[:4]) == ["t_s", "log_time_ns", "sequence", "message_index"]
        assert df["sequence"].tolist() == list(range(1, n + 1)), topic
        assert df["message_index"].tolist() == list(range(n))
        assert df["t_s"].tolist() == [t for t, _ in fl.messages(topic)]
    state = tables["/evader/telemetry/state"]
    msgs = [m for _, m in fl.messages("/evader/telemetry/state")]
    for col in ("north_m", "east_m", "down_m", "vn_mps", "yaw_rad"):
        assert state[col].tolist() == [getattr(m, col) for m in msgs]
    assert (state["source"] == "telemetry").all()
    pose = tables["/evader/pose"]
    assert {"timestamp_ns", "frame_id", "pose_position_m_x", "pose_position_m_z", "pose_orientation_w"} <= set(pose)
    assert (pose["timestamp_ns"] == pose["log_time_ns"]).all()
    # repeated fields: their own tables, keyed to the topic row
    tf = tables["/tf.transforms"]
    assert len(tf) == sum(len(m.transforms) for _, m in fl.messages("/tf"))
    assert {"translation_m_x", "rotation_w", "parent_frame_id", "child_frame_id", "transforms_index"} <= set(tf)
    dist = tables["/game/state.distances"]
    assert len(dist) == 2 * len(tables["/game/state"])  # two pursuers
    assert set(dist["pursuer"]) == {"pursuer_0", "pursuer_1"}
    last = fl.messages("/game/state")[-1][1]
    tail = dist[dist["message_index"] == len(tables["/game/state"]) - 1]
    assert tail["distance_m"].tolist() == [d.distance_m for d in last.distances]
    points = tables["/evader/mpc/prediction.entities.lines.points"]
    assert {"x_m", "y_m", "z_m", "entities_index", "lines_index", "points_index"} <= set(points)
    horizon = fl.messages("/evader/mpc/prediction")[3][1].entities[0].lines[0].points
    got = points[points["message_index"] == 3]
    assert got["x_m"].tolist() == [p.x for p in horizon]
    assert tables["/events"]["level"].isin(["DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]).all()
    assert "msg_t_s" in tables["/game/score_events"]  # ScoreEvent's own t_s next to the key column
    # one table by name, and a clear error for a wrong name
    assert read_table(log_2v1, "/game/state.distances").equals(dist)
    with pytest.raises(ExportError, match="no table '/nope'"):
        read_table(log_2v1, "/nope")


def test_selection_by_vehicle_and_topic_glob(log_2v1: Path) -> None:
    from sitl_peg.recorder import read_tables

    evader = read_tables(log_2v1, vehicle="evader")
    assert "/evader/state" in evader and "/game/state" in evader and "/events" in evader
    assert not any(t.startswith("/pursuer_") for t in evader)
    only = read_tables(log_2v1, topics="/pursuer_1/*state,/game/breaches")
    assert set(only) == {"/pursuer_1/state", "/pursuer_1/telemetry/state", "/game/breaches"}
    with pytest.raises(ExportError, match="no vehicle 'zed'.*evader, pursuer_0, pursuer_1"):
        read_tables(log_2v1, vehicle="zed")
    with pytest.raises(ExportError, match="no topic matches '/nope/\\*'"):
        read_tables(log_2v1, topics="/nope/*")


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_table_export_round_trips_through_pandas(
    log_2v1: Path, tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture
) -> None:
    from sitl_peg.recorder import read_tables

    out = tmp_path / fmt
    code, stdout, _ = _cli(["export", str(log_2v1), "--format", fmt, "--out", str(out)], capsys)
    assert code == 0 and "tables" in stdout
    index = pd.read_csv(out / "index.csv")
    expected = read_tables(log_2v1)
    assert sorted(index["table"]) == sorted(expected)
    read = pd.read_csv if fmt == "csv" else pd.read_parquet
    for row in index.itertuples():
        df = read(out / row.file)
        want = expected[row.table]
        assert (len(df), len(df.columns)) == (row.rows, row.columns) == want.shape, row.table
        assert list(df.columns) == list(want.columns)
        for col in want.columns:
            if pd.api.types.is_numeric_dtype(want[col]) or pd.api.types.is_bool_dtype(want[col]):
                np.testing.assert_array_equal(df[col].to_numpy(), want[col].to_numpy(), err_msg=f"{row.table} {col}")
            else:  # CSV cannot tell an empty string from a missing value
                got = ["" if pd.isna(v) else str(v) for v in df[col]]
                assert got == want[col].astype(str).tolist(), (row.table, col)
    # values straight from the MCAP: the file holds exactly what was logged
    fl = FlightLog(log_2v1)
    state = read(out / "evader" / f"telemetry/state.{fmt}")
    assert state["north_m"].tolist() == [m.north_m for _, m in fl.messages("/evader/telemetry/state")]
    assert state["t_s"].tolist() == [t for t, _ in fl.messages("/evader/telemetry/state")]
    breaches = read(out / "game" / f"breaches.{fmt}")
    assert breaches["depth_m"].tolist() == pytest.approx([0.8])


def test_table_export_default_folder_and_selection(
    log_2v1: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    log = tmp_path / "run.mcap"
    log.write_bytes(log_2v1.read_bytes())
    argv = ["export", str(log), "--format", "csv", "--vehicle", "pursuer_0", "--topics", "/pursuer_0/*"]
    code, _, _ = _cli(argv, capsys)
    assert code == 0
    index = pd.read_csv(tmp_path / "run_csv" / "index.csv")
    assert index["topic"].str.startswith("/pursuer_0/").all() and len(index) > 5


# ---------------------------------------------------------------------------------------------------- ULog
@pytest.fixture(scope="module")
def uav_ulog(log_home: Path, tmp_path_factory: pytest.TempPathFactory) -> ULog:
    out = tmp_path_factory.mktemp("ulog") / "uav.ulg"
    assert log_main(["export", str(log_home), "--format", "ulog", "--vehicle", "uav", "--out", str(out)]) == 0
    return ULog(str(out))


def _us(log_time_ns: int) -> int:
    return (log_time_ns - EPOCH_NS) // 1000


def test_ulog_topics_and_values_match_the_mcap(log_home: Path, uav_ulog: ULog) -> None:
    fl = FlightLog(log_home)
    u = uav_ulog
    assert not u.file_corruption
    names = {d.name for d in u.data_list}
    assert names == {
        "vehicle_local_position",
        "vehicle_local_position_groundtruth",
        "vehicle_attitude",
        "vehicle_attitude_groundtruth",
        "vehicle_angular_velocity",
        "vehicle_global_position",
        "vehicle_global_position_groundtruth",
        "vehicle_gps_position",
        "trajectory_setpoint",
        "vehicle_local_position_setpoint",
        "vehicle_attitude_setpoint",
        "vehicle_status",
        "vehicle_land_detected",
    }
    f32 = {"rtol": 1e-6, "atol": 1e-6}  # float fields are float32, as PX4 logs them

    def ds(name: str) -> dict[str, np.ndarray]:
        return u.get_dataset(name).data

    for topic, source in (
        ("vehicle_local_position", "/uav/telemetry/state"),
        ("vehicle_local_position_groundtruth", "/uav/state"),
    ):
        d, recs = ds(topic), fl.records(source)
        assert d["timestamp"].tolist() == [_us(r.log_time_ns) for r, _ in recs]
        for ulog_field, mcap_field in (("x", "north_m"), ("y", "east_m"), ("z", "down_m"), ("vx", "vn_mps"),
                                       ("vy", "ve_mps"), ("vz", "vd_mps"), ("heading", "yaw_rad")):
            np.testing.assert_allclose(d[ulog_field], [getattr(m, mcap_field) for _, m in recs], **f32)
        assert d["ref_lat"][0] == HOME.latitude_deg and d["ref_lon"][0] == HOME.longitude_deg
        assert d["xy_valid"].all() and d["xy_global"].all()
    for topic, source in (("vehicle_attitude", "/uav/telemetry/pose"), ("vehicle_attitude_groundtruth", "/uav/pose")):
        d, recs = ds(topic), fl.records(source)
        o = [m.pose.orientation for _, m in recs]
        for i, comp in enumerate("wxyz"):  # PX4 order w, x, y, z
            np.testing.assert_allclose(d[f"q[{i}]"], [getattr(q, comp) for q in o], **f32)
    # pyulog's PX4 helper (as Flight Review uses it) turns q into the Euler angles the MCAP logged
    PX4ULog(u).add_roll_pitch_yaw()
    for topic, source in (("vehicle_attitude", "/uav/telemetry/state"), ("vehicle_attitude_groundtruth", "/uav/state")):
        d, states = ds(topic), [m for _, m in fl.records(source)]
        for angle in ("roll", "pitch", "yaw"):
            np.testing.assert_allclose(d[angle], [getattr(m, f"{angle}_rad") for m in states], **f32)
    truth = [m for _, m in fl.records("/uav/state")]
    d = ds("vehicle_angular_velocity")
    np.testing.assert_allclose(d["xyz[0]"], [m.roll_rate_radps for m in truth], **f32)
    np.testing.assert_allclose(d["xyz[2]"], [m.yaw_rate_radps for m in truth], **f32)
    # global position from the logged home
    d = ds("vehicle_global_position_groundtruth")
    lla = [ned_to_global(HOME, m.north_m, m.east_m, m.down_m) for m in truth]
    np.testing.assert_allclose(d["lat"], [a[0] for a in lla], rtol=0, atol=1e-12)  # double
    np.testing.assert_allclose(d["lon"], [a[1] for a in lla], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d["alt"], [a[2] for a in lla], rtol=1e-6)
    gps = ds("vehicle_gps_position")
    assert gps["lat"].tolist() == [round(a[0] * 1e7) for a in lla]  # int32 degE7, as Flight Review reads it
    assert gps["alt"].tolist() == [round(a[2] * 1e3) for a in lla]  # mm
    assert (gps["fix_type"] == 3).all()
    assert gps["time_utc_usec"][0] == EPOCH_NS // 1000
    # setpoints: NaN stays "not commanded"
    d, recs = ds("trajectory_setpoint"), fl.records("/uav/setpoint")
    np.testing.assert_allclose(d["position[0]"], [m.position_north_m for _, m in recs], **f32)
    np.testing.assert_allclose(d["velocity[1]"], [m.velocity_east_mps for _, m in recs], **f32)
    np.testing.assert_allclose(d["yaw"], [m.yaw_rad for _, m in recs], **f32)
    assert np.isnan(d["jerk[0]"]).all()
    att_sp = [m for _, m in recs if m.kind == "attitude"]
    assert np.isnan([m.position_north_m for m in att_sp]).all() and len(att_sp) == 10
    d = ds("vehicle_local_position_setpoint")
    np.testing.assert_allclose(d["vz"], [m.velocity_down_mps for _, m in recs], **f32)
    d = ds("vehicle_attitude_setpoint")
    assert len(d["timestamp"]) == len(att_sp)
    np.testing.assert_allclose(d["q_d[3]"], [m.q_z for m in att_sp], **f32)
    np.testing.assert_allclose(d["thrust_body[2]"], -0.6, **f32)


def test_ulog_status_maps_flight_modes_and_arming(uav_ulog: ULog) -> None:
    d = uav_ulog.get_dataset("vehicle_status").data
    t = [round(s[0] * 1e6) for s in STATUS]
    assert d["timestamp"].tolist() == t
    assert d["nav_state"].tolist() == [31, 17, 17, 14, 18]  # no PX4 mode, AUTO_TAKEOFF, OFFBOARD, AUTO_LAND
    assert d["arming_state"].tolist() == [1, 2, 2, 2, 2]  # DISARMED, ARMED
    assert d["armed_time"].tolist() == [0, t[1], t[1], t[1], t[1]]
    assert d["takeoff_time"].tolist() == [0, 0, t[2], t[2], t[2]]
    assert d["nav_state_timestamp"].tolist() == [t[0], t[1], t[1], t[3], t[4]]
    assert uav_ulog.get_dataset("vehicle_land_detected").data["landed"].tolist() == [1, 1, 0, 0, 0]


def test_ulog_info_parameters_and_logging_messages(uav_ulog: ULog) -> None:
    u = uav_ulog
    info = u.msg_info_dict
    assert info["sys_name"] == "sitl-peg" and info["ver_sw"] == "9.8.7" and info["sys_uuid"] == "uav"
    assert info["sys_toolchain_ver"] == "3.11.9" and info["time_ref_utc"] == 0
    assert info["sitl_peg_mission_name"] == "export_check" and info["sitl_peg_seed"] == "7"
    assert u.msg_info_multiple_dict["sitl_peg_mission_toml"] == [[MISSION_WITH_HOME]]
    assert u.msg_info_multiple_dict["sitl_peg_airframe_toml"] == [[X500.read_text()]]
    af = load_airframe(X500)
    table = ParamTable.for_airframe(af)
    assert u.initial_parameters == {"MAV_TYPE": 2} | {name: table.get(name) for name in airframe_seeds(af)}
    assert PX4ULog(u).get_mav_type() == "Quadrotor"
    assert u.initial_parameters["MPC_XY_VEL_MAX"] == pytest.approx(12.0)
    assert u.initial_parameters["BAT_N_CELLS"] == 4 and isinstance(u.initial_parameters["BAT_N_CELLS"], int)
    logged = [(m.log_level_str(), m.timestamp, m.message) for m in u.logged_messages]
    assert ("DEBUG", 200_000, "debug detail") in logged
    assert ("ERROR", 600_000, "solver trouble") in logged
    assert ("INFO", 800_000, "[referee] score: capture") in logged
    assert ("EMERGENCY", 1_200_000, "[orchestrator] run cannot go on") in logged
    assert any(m.startswith("uav: mode - -> UNKNOWN") for _, _, m in logged)  # the recorder's status events
    assert not any("other vehicle" in m for _, _, m in logged)  # another vehicle's events stay in its file
    stamps = [m.timestamp for m in u.logged_messages]
    assert stamps == sorted(stamps)


def test_ulog_export_writes_one_file_per_vehicle(
    log_2v1: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "ulogs"
    code, stdout, _ = _cli(["export", str(log_2v1), "--format", "ulog", "--out", str(out)], capsys)
    assert code == 0
    files = sorted(out.glob("*.ulg"))
    assert [f.name for f in files] == [f"two_vs_one_{v}.ulg" for v in ("evader", "pursuer_0", "pursuer_1")]
    fl = FlightLog(log_2v1)
    for f in files:
        u = ULog(str(f))
        assert not u.file_corruption and str(f) in stdout
        vehicle = f.stem.removeprefix("two_vs_one_")
        assert u.msg_info_dict["sys_uuid"] == vehicle
        for d in u.data_list:
            ts = d.data["timestamp"]
            assert (np.diff(ts.astype(np.int64)) >= 0).all(), d.name  # µs, monotonic per topic
        lp = u.get_dataset("vehicle_local_position").data
        assert len(lp["x"]) == fl.topics()[f"/{vehicle}/telemetry/state"]
        assert lp["timestamp"][-1] == 4_000_000  # 4 s of sim time
        assert "vehicle_global_position" not in {d.name for d in u.data_list}  # the synthetic mission has no home
        solver = u.get_dataset("sitl_peg_solver").data
        np.testing.assert_allclose(
            solver["solve_time_ms"], [m.solve_time_ms for _, m in fl.messages(f"/{vehicle}/solver")]
        )
    breach = [m.message for m in ULog(str(files[0])).logged_messages if m.log_level_str() == "WARNING"]
    assert any("volume breach" in m for m in breach)
    # --out FILE.ulg needs one vehicle; --topics selects uORB topics
    code, _, err = _cli(["export", str(log_2v1), "--format", "ulog", "--out", str(tmp_path / "x.ulg")], capsys)
    assert code == 2 and "add --vehicle NAME" in err and not (tmp_path / "x.ulg").exists()
    one = tmp_path / "p1.ulg"
    args = ["export", str(log_2v1), "--format", "ulog", "--vehicle", "pursuer_1", "--out", str(one)]
    assert _cli([*args, "--topics", "vehicle_local_position*,vehicle_status"], capsys)[0] == 0
    assert {d.name for d in ULog(str(one)).data_list} == {
        "vehicle_local_position",
        "vehicle_local_position_groundtruth",
        "vehicle_local_position_setpoint",
        "vehicle_status",
    }
    code, _, err = _cli([*args, "--topics", "nope*"], capsys)
    assert code == 2 and "matches no uORB topic" in err
    code, _, err = _cli([*args, "--topics", "vehicle_gps_position"], capsys)
    assert code == 2 and "no data for pursuer_1's ULog in the uORB topics 'vehicle_gps_position'" in err
    assert "need a [home]" in err


# ---------------------------------------------------------------------------------------------------- bad input
def test_damaged_log_exports_what_is_readable_and_says_how_much(
    log_2v1: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    cut = _cut(log_2v1, tmp_path)
    report = check_log(cut)
    assert not report.intact and report.messages > 0
    code, _, err = _cli(["export", str(cut), "--format", "csv", "--out", str(tmp_path / "csv")], capsys)
    assert code == 1
    assert str(cut) in err and "damaged log: unreadable from byte" in err
    assert f"exported the {report.messages} messages that could be read" in err
    index = pd.read_csv(tmp_path / "csv" / "index.csv")
    assert index["rows"][index["topic"] == index["table"]].sum() == report.messages
    code, _, err = _cli(["export", str(cut), "--format", "ulog", "--out", str(tmp_path / "u")], capsys)
    assert code == 1 and "damaged log" in err
    u = ULog(str(tmp_path / "u" / f"{cut.stem}_evader.ulg"))
    first = u.logged_messages[0]
    assert first.log_level_str() == "WARNING" and "damaged log" in first.message
    # --recover keeps the sequence numbers, so what was lost shows as a gap nowhere but at the end
    fixed = tmp_path / "fixed.mcap"
    assert log_main(["check", str(cut), "--recover", str(fixed)]) == 1
    capsys.readouterr()
    seqs: dict[str, list[int]] = defaultdict(list)
    for _, channel, message in _raw_messages(fixed):
        seqs[channel.topic].append(message.sequence)
    assert all(s == list(range(1, len(s) + 1)) for s in seqs.values())


def _written(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _foreign_mcap(path: Path) -> Path:
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2", library="someone else")
        sid = w.register_schema(name="Temperature", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/sensor/temp", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=b'{"c": 21.5}')
        w.finish()
    return path


def _empty_sitl_peg_mcap(path: Path) -> Path:
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="sitl-peg", library="sitl-peg recorder")
        w.finish()
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: _written(p, b"not a log\n"), "not an MCAP file"),
        (lambda p: _written(p, b""), "empty file (0 bytes)"),
        (lambda p: p, "no such log file"),
        (
            _foreign_mcap,
            "not a sitl-peg flight log: no sitl_peg.* channels and profile 'ros2' (1 channels: /sensor/temp)",
        ),
        (_empty_sitl_peg_mcap, "the log holds no messages to export"),
        (lambda p: _written(p, b"\x89MCAP0\r\n\x01\x00"), "no messages to export (damaged log: unreadable from byte 8"),
    ],
    ids=["text", "empty", "missing", "foreign", "no-messages", "cut-in-header"],
)
@pytest.mark.parametrize("fmt", ["csv", "ulog"])
def test_bad_input_is_a_clear_message_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture, make, message: str, fmt: str
) -> None:
    path = make(tmp_path / "bad.mcap")
    code, stdout, err = _cli(["export", str(path), "--format", fmt, "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    assert err.startswith(f"sitl-peg log export: {tmp_path / 'bad.mcap'}") and message in err
    assert not (tmp_path / "out").exists() and not stdout


def test_bad_usage_is_exit_2_without_traceback(log_2v1: Path, tmp_path: Path) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    for argv in (
        ["log", "export", str(text), "--format", "ulog"],
        ["log", "export", str(log_2v1), "--format", "xlsx"],
        ["log", "export", str(log_2v1), "--format", "csv", "--vehicle", "nobody", "--out", str(tmp_path / "o")],
    ):
        res = subprocess.run(
            [sys.executable, "-c", "import sys; from sitl_peg.cli import main; sys.exit(main())", *argv],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert res.returncode == 2, (argv, res.stderr)
        assert "Traceback" not in res.stderr and res.stderr.strip(), argv
