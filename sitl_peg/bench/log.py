"""``sitl-peg bench log``: what logging costs the control loop, how big the logs get, how fast they convert.

Workload: :func:`sitl_peg.recorder.synthetic.run_synthetic_match` (50 Hz truth + telemetry + setpoints, 10 Hz
plans of 20 steps with predicted opponents, 10 Hz game state), 1-vs-1 and 3-vs-1. The logging cost is the time
spent inside the run sinks (MCAP: serialisation, chunking, zstd, writes) divided by vehicle-steps (setpoint
ticks x vehicles), in CPU time of the calling thread; "% of period" is that cost for all vehicles of one tick against the 20 ms setpoint period.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import rerun as rr

from sitl_peg.bench import BenchResult
from sitl_peg.recorder.synthetic import run_synthetic_match
from sitl_peg.replay.convert import convert_log
from sitl_peg.replay.live import RerunLiveSink, RerunLiveView

CONTROL_PERIOD_S = 0.02


def _one(
    tmp: Path, pursuers: int, duration_s: float, repeats: int
) -> dict[str, object]:
    name = f"{pursuers}v1"
    mcap = tmp / f"{name}.mcap"
    runs = [
        run_synthetic_match(mcap, pursuers=pursuers, duration_s=duration_s, seed=7)
        for _ in range(repeats)
    ]
    res = min(
        runs, key=lambda r: r.write_cpu_s
    )  # least disturbed by the other jobs on the machine
    vehicles = pursuers + 1
    us = res.write_cpu_s / res.vehicle_steps * 1e6
    wall_us = res.write_time_s / res.vehicle_steps * 1e6
    minutes = res.duration_s / 60.0
    conv = convert_log(mcap, tmp / f"{name}.rrd")
    # the same run with the live view attached (a file sink stands in for the viewer connection)
    stream = rr.RecordingStream("sitl_peg_bench_live")
    stream.save(tmp / f"{name}_live.rrd")
    names = [f"pursuer_{i}" for i in range(pursuers)] + ["evader"]
    view = RerunLiveView(names, names[:-1], sink=stream, batch_period_s=1.0)
    live_mcap = tmp / f"{name}_live.mcap"
    live = run_synthetic_match(
        live_mcap,
        pursuers=pursuers,
        duration_s=duration_s,
        seed=7,
        sinks=(RerunLiveSink(view),),
    )
    live_us = live.write_cpu_s / live.vehicle_steps * 1e6
    return {
        "scenario": name,
        "flight_s": res.duration_s,
        "log_cpu_us_per_vehicle_step": us,
        "log_wall_us_per_vehicle_step": wall_us,
        "log_pct_of_20ms": 100.0 * us * vehicles * 1e-6 / CONTROL_PERIOD_S,
        "with_live_cpu_us_per_vehicle_step": live_us,
        "with_live_pct_of_20ms": 100.0 * live_us * vehicles * 1e-6 / CONTROL_PERIOD_S,
        "mcap_MB_per_min": mcap.stat().st_size / 1e6 / minutes,
        "convert_s_per_min": conv.seconds / minutes,
        "rrd_MB_per_min": conv.rrd_path.stat().st_size / 1e6 / minutes,
    }


def run(quick: bool) -> BenchResult:
    duration = 20.0 if quick else 60.0
    with tempfile.TemporaryDirectory(prefix="sitl_peg_bench_log_") as d:
        rows = [_one(Path(d), p, duration, 1 if quick else 3) for p in (1, 3)]
    worst_log = max(float(r["log_pct_of_20ms"]) for r in rows)  # type: ignore[arg-type]
    worst_conv = max(float(r["convert_s_per_min"]) for r in rows)  # type: ignore[arg-type]
    return BenchResult(
        area="log",
        title="Flight-log cost: MCAP recorder on the control loop, file size, Rerun conversion",
        rows=rows,
        summary={
            "worst_log_pct_of_control_period": worst_log,
            "aim_log_below_5pct": worst_log < 5.0,
            "worst_convert_s_per_min": worst_conv,
            "aim_convert_below_2s_per_min": worst_conv < 2.0,
        },
        notes=[
            (
                "log cost = CPU time of the calling thread inside RunRecorder calls / (setpoint ticks x vehicles), "
                "best of the repeats; wall time shown too (it includes preemption by other jobs); includes zstd chunk "
                "compression (~1.5 ms per 256 KiB chunk, about once a second)"
            ),
            "% of 20ms = cost per vehicle-step x vehicles / 20 ms setpoint period",
            (
                "with_live adds RerunLiveView (send_columns batched every 1 s) to the same calls; Rerun encodes and "
                "ships batches on its own native threads, which this per-thread CPU figure does not include"
            ),
            "machine shared with other jobs: compare rows within one run",
        ],
    )
