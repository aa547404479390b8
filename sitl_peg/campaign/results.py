"""A campaign's results folder: one JSON record per finished match (durable, written as it finishes), and the
tables built from them.

Layout of ``DIR``::

    campaign.toml         the campaign file as run
    runs.jsonl            one line per invocation: command line, versions, executor, start/end, matches run
    matches/<id>.json     one record per finished match (ok, aborted or error), written atomically
                          (temporary file, fsync, rename): a killed campaign loses only the matches in flight
    matches.parquet       one row per match   } rebuilt from matches/ after every invocation
    games.parquet         one row per game    }
    summary.json          per (mission, variant): counts, rates, medians
    logs/<id>/            MCAP logs of the recorded matches

Why Parquet: the columns keep their types (integers, booleans, floats with NaN for "never captured", strings),
so pandas reads back exactly what was written, with no CSV quoting of JSON cells; pyarrow is already installed
(Rerun's SDK depends on it) and ``pandas.read_parquet`` opens the files directly.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

#: columns whose values depend on the machine (timing), not on the match; every other column of a row is a
#: function of (mission, variant, seed, fleet) on the direct fleet
TIMING_COLUMNS: frozenset[str] = frozenset({
    "wall_duration_s", "cpu_s", "log_path", "traceback", "over_budget_pursuer", "over_budget_evader", "off_schedule",
    *(f"{stat}_{side}" for side in ("pursuer", "evader")
      for stat in ("solve_ms_p50", "solve_ms_p99", "solve_s_total", "cpu_ms_p50", "cpu_ms_p99", "cpu_s_total")),
})  # fmt: skip


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (np.floating, np.integer)):
        return _clean(value.item())
    if isinstance(value, Mapping):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


class ResultStore:
    """The results folder of one campaign (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.matches_dir = self.root / "matches"

    # ------------------------------------------------------------------ records
    def save(self, record: Mapping[str, Any]) -> Path:
        path = self.matches_dir / f"{record['match_id']}.json"
        atomic_write_text(path, json.dumps(_clean(dict(record)), indent=1))
        return path

    def finished(self) -> set[str]:
        """Match ids with a record (ok, aborted or error)."""
        if not self.matches_dir.is_dir():
            return set()
        return {p.stem for p in self.matches_dir.glob("*.json")}

    def records(self) -> list[dict[str, Any]]:
        out = []
        for p in sorted(self.matches_dir.glob("*.json")) if self.matches_dir.is_dir() else []:
            try:
                out.append(json.loads(p.read_text(encoding="utf-8")))
            except (OSError, json.JSONDecodeError):
                continue  # a record is written atomically; anything unreadable is not one of ours
        return out

    def drop(self, match_ids: Iterable[str]) -> None:
        for mid in match_ids:
            with contextlib.suppress(OSError):
                (self.matches_dir / f"{mid}.json").unlink()

    # ------------------------------------------------------------------ tables
    def tables(self) -> tuple[Any, Any]:
        """(matches, games) as pandas DataFrames, sorted by key (independent of finishing order)."""
        import pandas as pd

        recs = self.records()
        matches = pd.DataFrame([r["match"] for r in recs])
        games = pd.DataFrame([g for r in recs for g in r.get("games", [])])
        matches = _order(matches, ["mission", "variant", "seed"])
        games = _order(games, ["mission", "variant", "seed", "game"])
        return matches, games

    def write_tables(self) -> dict[str, Any]:
        matches, games = self.tables()
        self.root.mkdir(parents=True, exist_ok=True)
        matches.to_parquet(self.root / "matches.parquet", index=False)
        games.to_parquet(self.root / "games.parquet", index=False)
        summary = summarise(matches, games)
        atomic_write_text(self.root / "summary.json", json.dumps(_clean(summary), indent=2))
        return summary

    def append_run(self, info: Mapping[str, Any]) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / "runs.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(_clean(dict(info))) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def runs(self) -> list[dict[str, Any]]:
        path = self.root / "runs.jsonl"
        if not path.exists():
            return []
        out = []
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out


def _order(df: Any, keys: list[str]) -> Any:
    if df.empty:
        return df
    return df.sort_values([k for k in keys if k in df.columns], kind="stable").reset_index(drop=True)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (95 % by default) of a rate ``successes / n``; (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def _median(series: Any) -> float:
    vals = series.dropna()
    return float(vals.median()) if len(vals) else math.nan


def _least(series: Any) -> float:
    vals = series.dropna()
    return float(vals.min()) if len(vals) else math.nan


def summarise(matches: Any, games: Any) -> dict[str, Any]:
    """Per (mission, variant): matches, errors, pursuer match and game win rates and game capture rate with Wilson
    95 % intervals, medians of time to first capture (captured games), time-point share and closest approach, and
    the least distance between two pursuers in any game."""
    groups: list[dict[str, Any]] = []
    if matches.empty:
        return {"groups": groups, "matches": 0}
    for (mission, variant), m in matches.groupby(["mission", "variant"], sort=True):
        ok = m[m["status"] != "error"]
        g = games[(games["mission"] == mission) & (games["variant"] == variant)] if not games.empty else games
        g = g[g["game_winner"] != "void"] if not g.empty else g
        n_match, n_game = len(ok), len(g)
        match_wins = int((ok.get("winner") == "pursuer").sum()) if n_match else 0
        game_wins = int((g["game_winner"] == "pursuer").sum()) if n_game else 0
        captured = int(g["captured"].sum()) if n_game else 0
        entry = {
            "mission": mission,
            "variant": variant,
            "matches": int(len(m)),
            "errors": int((m["status"] == "error").sum()),
            "aborted": int((m["status"] == "aborted").sum()),
            "games": n_game,
            "starts": int(g[["seed", "set_index"]].drop_duplicates().shape[0]) if n_game and "set_index" in g else 0,
            "pursuer_match_win_rate": match_wins / n_match if n_match else math.nan,
            "pursuer_match_win_ci95": wilson_interval(match_wins, n_match),
            "pursuer_game_win_rate": game_wins / n_game if n_game else math.nan,
            "pursuer_game_win_ci95": wilson_interval(game_wins, n_game),
            "capture_rate": captured / n_game if n_game else math.nan,
            "capture_ci95": wilson_interval(captured, n_game),
            "time_to_first_capture_s_median": _median(g["time_to_first_capture_s"]) if n_game else math.nan,
            "time_point_share_pursuer_mean": float(g["time_point_share_pursuer"].mean()) if n_game else math.nan,
            "closest_approach_m_median": _median(g["closest_approach_m"]) if n_game else math.nan,
            "pursuer_separation_min_m": _least(g["pursuer_separation_min_m"]) if n_game and "pursuer_separation_min_m" in g else math.nan,
            "breaches_pursuer": int(ok["breaches_pursuer"].sum()) if n_match and "breaches_pursuer" in ok else 0,
            "breaches_evader": int(ok["breaches_evader"].sum()) if n_match and "breaches_evader" in ok else 0,
            "solve_ms_p50_pursuer_median": _median(ok["solve_ms_p50_pursuer"]) if n_match and "solve_ms_p50_pursuer" in ok else math.nan,
            "solve_ms_p99_pursuer_median": _median(ok["solve_ms_p99_pursuer"]) if n_match and "solve_ms_p99_pursuer" in ok else math.nan,
            "solve_ms_p50_evader_median": _median(ok["solve_ms_p50_evader"]) if n_match and "solve_ms_p50_evader" in ok else math.nan,
            "cpu_ms_p50_pursuer_median": _median(ok["cpu_ms_p50_pursuer"]) if n_match and "cpu_ms_p50_pursuer" in ok else math.nan,
            "cpu_ms_p99_pursuer_median": _median(ok["cpu_ms_p99_pursuer"]) if n_match and "cpu_ms_p99_pursuer" in ok else math.nan,
            "fallbacks_pursuer": int(ok["fallbacks_pursuer"].sum()) if n_match and "fallbacks_pursuer" in ok else 0,
            "wall_s_total": float(m["wall_duration_s"].sum()) if "wall_duration_s" in m else 0.0,
            "sim_s_total": float(ok["sim_duration_s"].sum()) if n_match and "sim_duration_s" in ok else 0.0,
        }
        groups.append(entry)
    return {"groups": groups, "matches": int(len(matches)), "errors": int((matches["status"] == "error").sum())}
