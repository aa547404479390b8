"""Runs a campaign: the matches not yet finished, on an executor, each record saved the moment it arrives.

``run_campaign`` writes into a results folder (:mod:`sitl_peg.campaign.results`): a new folder, or with
``resume=True`` the folder of an interrupted run of the same campaign file, skipping every (mission, variant, seed)
with a record. The tables and the summary are rebuilt at the end of every invocation, also after Ctrl-C.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from sitl_peg.campaign.executors import MatchExecutor, make_executor
from sitl_peg.campaign.results import ResultStore
from sitl_peg.campaign.spec import Campaign, CampaignError, MatchKey
from sitl_peg.campaign.worker import MatchTask, write_log_dir


@dataclass
class CampaignRun:
    """What one invocation did."""

    out_dir: Path
    planned: int  # matches of the chosen seed set
    skipped: int  # already finished (resume)
    ran: int = 0
    errors: int = 0
    wall_s: float = 0.0
    interrupted: bool = False
    executor: str = ""
    workers: int = 0
    summary: dict[str, Any] = field(default_factory=dict)


def software_versions() -> dict[str, str]:
    from sitl_peg.orchestrator.run import software_versions as base

    versions = dict(base())
    for mod in ("scipy", "pandas", "pyarrow", "matplotlib", "dask", "distributed"):
        try:
            versions[mod] = str(__import__(mod).__version__)
        except Exception:  # noqa: BLE001 - a version we cannot read is simply not listed
            pass
    return versions


def tasks_for(campaign: Campaign, keys: Sequence[MatchKey], out_dir: Path, seed_set: str,
              inject_errors: Mapping[str, str] | None = None) -> list[MatchTask]:  # fmt: skip
    held = set(campaign.held_back_seeds)
    errors = dict(inject_errors or {})
    return [
        MatchTask(
            campaign=campaign.name, key=k, seed_set="held_back" if k.seed in held else "report",
            mission=campaign.resolved[(k.mission, k.variant)], fleet=campaign.fleet, speed_factor=campaign.speed_factor,
            log_dir=write_log_dir(out_dir, k) if campaign.records(k) else None, inject_error=errors.get(k.id),
        )  # fmt: skip
        for k in keys
    ]


def _progress(total: int, initial: int, enabled: bool, stream: TextIO) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="match", desc="campaign", disable=not enabled, file=stream,
                smoothing=0.1, dynamic_ncols=True)  # fmt: skip


def run_campaign(
    campaign: Campaign,
    out_dir: str | Path,
    *,
    resume: bool = False,
    seeds: str = "report",
    executor: MatchExecutor | None = None,
    workers: int | None = None,
    dask: str | None = None,
    serial: bool = False,
    limit: int | None = None,
    retry_errors: bool = False,
    progress: bool = True,
    stream: TextIO | None = None,
    command_line: Sequence[str] = (),
    inject_errors: Mapping[str, str] | None = None,
) -> CampaignRun:
    """Run the matches of ``seeds`` ("report", "held_back" or "all") that have no record yet (see the module
    docstring). ``limit`` caps how many run in this invocation; ``retry_errors`` runs failed matches again."""
    out = Path(out_dir)
    store = ResultStore(out)
    stream = stream if stream is not None else sys.stderr
    stored = out / "campaign.toml"
    finished = store.finished()
    if finished and not resume:
        raise CampaignError(campaign.source, "", f"{out} already holds {len(finished)} match results: "
                            "pass --resume to go on where it stopped, or choose another output folder")  # fmt: skip
    if stored.exists() and campaign.source_text and stored.read_text(encoding="utf-8") != campaign.source_text:
        raise CampaignError(campaign.source, "", f"{out} was started from a different campaign file ({stored}); "
                            "results of two campaigns do not mix: choose another output folder")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    if campaign.source_text and not stored.exists():
        stored.write_text(campaign.source_text, encoding="utf-8")
    keys = campaign.keys(seeds)
    if retry_errors:
        failed = {r["match_id"] for r in store.records() if r.get("error")}
        store.drop(failed)
        finished -= failed
    todo = [k for k in keys if k.id not in finished]
    if limit is not None:
        todo = todo[: max(0, limit)]
    run = CampaignRun(out, planned=len(keys), skipped=len(keys) - len([k for k in keys if k.id not in finished]))
    own_executor = executor is None
    wall0 = time.monotonic()
    started = datetime.now(UTC).isoformat(timespec="seconds")
    ex: MatchExecutor | None = executor
    bar = None
    try:
        if todo:
            if ex is None:
                ex = make_executor("serial" if serial else "pool", workers=workers, dask=dask)
            run.executor, run.workers = ex.name, ex.workers
            print(f"campaign {campaign.name}: {len(todo)} matches to run ({run.skipped} of {run.planned} already done) "
                  f"on {ex.name} x{ex.workers} -> {out}", file=stream)  # fmt: skip
            bar = _progress(run.planned, run.skipped, progress, stream)
            tasks = tasks_for(campaign, todo, out, seeds, inject_errors)
            for task, record in ex.run(tasks):
                store.save(record)
                if record.get("error"):
                    run.errors += 1  # for the progress bar; the run's record counts from the store below
                    bar.write(f"match {task.key.id} failed: {record['error']}")
                bar.update(1)
                bar.set_postfix(errors=run.errors, refresh=False)
    except KeyboardInterrupt:
        run.interrupted = True
    finally:
        if bar is not None:
            bar.close()
        if own_executor and ex is not None:
            ex.close()
        run.wall_s = time.monotonic() - wall0
        # what this run saved, read back from the store: an interrupt can land between a save and the counting
        saved_now = {k.id for k in todo} & store.finished()
        run.ran = len(saved_now)
        run.errors = sum(1 for r in store.records() if r.get("match_id") in saved_now and r.get("error"))
        if run.interrupted:
            print(f"\ncampaign interrupted: {run.ran} matches finished this run are saved; --resume goes on", file=stream)
        run.summary = store.write_tables() if store.finished() else {}
        store.append_run({
            "started_utc": started, "wall_s": run.wall_s, "command_line": list(command_line) or list(sys.argv),
            "campaign_file": campaign.source, "seeds": seeds, "executor": run.executor, "workers": run.workers,
            "fleet": campaign.fleet, "speed_factor": "max" if math.isinf(campaign.speed_factor) else campaign.speed_factor,
            "compute_latency_s": campaign.compute_latency_s, "guidance_time_budget_s": campaign.guidance_time_budget_s,
            "ran": run.ran, "errors": run.errors, "skipped": run.skipped, "interrupted": run.interrupted,
            "load_avg_1min_at_end": os.getloadavg()[0], "software_versions": software_versions(),
        })  # fmt: skip
    return run
