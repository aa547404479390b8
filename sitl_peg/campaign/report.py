"""The campaign report: results tables in, files out (one self-contained HTML, Markdown with PNG figures beside it).

:func:`render_report` is pure: it takes :class:`Section` objects (a campaign's match and game tables, its question,
how it was run) and writes ``report.html`` (figures embedded as base64 PNG), ``report.md`` and ``figures/*.png``.
:func:`build_report` reads results folders into sections and calls it.

Per section: a table per (mission, variant) with match/game win and capture rates and their Wilson 95 % intervals,
time to first capture, time-point share, closest approach, breaches, solver time and fallbacks; a solver-cost table
(decisions and solver seconds per game); matplotlib figures: the rates with their intervals, and ECDFs of time to
first capture (captured games), time-point share, closest approach and per-game median solve time; the exact
command lines and software versions of every invocation that produced the results, and the campaign file.
When two sections hold the same (mission, variant, seed) matches flown on different fleets, a fleet-agreement table
compares capture rate, time-point share and closest approach against stated tolerances.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sitl_peg.campaign.results import ResultStore, summarise, wilson_interval

#: fleet agreement tolerances (SITL vs direct on the same seeds): absolute differences
AGREEMENT_TOLERANCES: dict[str, float] = {
    "capture_rate": 0.20,  # share of games with a capture
    "time_point_share_pursuer": 0.10,  # mean per-game share of the pursuers' time-points
    "closest_approach_m": 0.75,  # median per-game closest approach, metres
}


@dataclass
class Section:
    name: str
    matches: Any  # pandas DataFrame, one row per match
    games: Any  # pandas DataFrame, one row per game
    question: str = ""
    description: str = ""
    runs: list[dict[str, Any]] = field(default_factory=list)
    campaign_toml: str = ""
    #: (mission, variant) in the campaign file's order; groups not listed follow, sorted
    order: list[tuple[str, str]] = field(default_factory=list)

    def rank(self, key: tuple[str, str]) -> tuple[int, tuple[str, str]]:
        return (self.order.index(key) if key in self.order else len(self.order), key)


@dataclass
class _Figure:
    name: str
    caption: str
    png: bytes


# ----------------------------------------------------------------------------------------------- numbers
def _f(x: Any, digits: int = 2) -> str:
    if x is None:
        return "-"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(v):
        return "-"
    return f"{v:.{digits}f}"


def _rate(rate: float, ci: Sequence[float] | None) -> str:
    if rate is None or (isinstance(rate, float) and math.isnan(rate)):
        return "-"
    lo, hi = ci if ci is not None else (math.nan, math.nan)
    return f"{100 * rate:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"


def group_table(summary: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["mission", "variant", "matches", "games", "starts", "pursuer match wins [95 % CI]", "pursuer game wins [95 % CI]",
            "games with a capture [95 % CI]", "time to first capture, median s", "pursuer time-point share, mean",
            "closest approach, median m", "least pursuer separation m", "breaches P/E", "pursuer solve p50 / p99 ms (wall)",
            "evader solve p50 ms (wall)", "pursuer fallbacks", "errors"]  # fmt: skip
    rows = []
    for g in summary.get("groups", []):
        rows.append([
            g["mission"], g["variant"], str(g["matches"]), str(g["games"]), str(g.get("starts", "-")),
            _rate(g["pursuer_match_win_rate"], g["pursuer_match_win_ci95"]),
            _rate(g["pursuer_game_win_rate"], g["pursuer_game_win_ci95"]),
            _rate(g["capture_rate"], g["capture_ci95"]),
            _f(g["time_to_first_capture_s_median"], 1), _f(g["time_point_share_pursuer_mean"], 3),
            _f(g["closest_approach_m_median"]), _f(g.get("pursuer_separation_min_m")),
            f"{g['breaches_pursuer']}/{g['breaches_evader']}",
            f"{_f(g['solve_ms_p50_pursuer_median'], 1)} / {_f(g['solve_ms_p99_pursuer_median'], 1)}",
            _f(g["solve_ms_p50_evader_median"], 1), str(g["fallbacks_pursuer"]), str(g["errors"]),
        ])  # fmt: skip
    return head, rows


def solver_cost_table(games: Any, section: Section | None = None) -> tuple[list[str], list[list[str]]]:
    """Per (mission, variant): game time, decisions and solver CPU seconds per game, CPU and wall ms per decision
    (CPU: ``time.process_time`` around each decision on the direct fleet; wall: as the match loop measured it)."""
    head = ["mission", "variant", "games", "game time, median s", "pursuer decisions / game",
            "pursuer solver CPU s / game, median", "pursuer solver CPU s, all games", "pursuer CPU ms / decision",
            "pursuer CPU ms / decision p50 / p99 (per-game medians)", "pursuer wall ms / decision",
            "evader CPU ms / decision"]  # fmt: skip
    rows: list[list[str]] = []
    if games.empty:
        return head, rows
    groups = list(games.groupby(["mission", "variant"], sort=True))
    if section is not None:
        groups.sort(key=lambda kg: section.rank(kg[0]))
    for (mission, variant), all_games in groups:
        g = all_games[all_games["game_winner"] != "void"]
        dec_p = float(g["decisions_pursuer"].sum())
        dec_e = float(g["decisions_evader"].sum())
        cpu_p = g["cpu_s_total_pursuer"] if "cpu_s_total_pursuer" in g else g["solve_s_total_pursuer"] * math.nan
        cpu_e = g["cpu_s_total_evader"] if "cpu_s_total_evader" in g else g["solve_s_total_evader"] * math.nan
        p50 = g["cpu_ms_p50_pursuer"].median() if "cpu_ms_p50_pursuer" in g else math.nan
        p99 = g["cpu_ms_p99_pursuer"].median() if "cpu_ms_p99_pursuer" in g else math.nan
        rows.append([
            mission, variant, str(len(g)), _f(g["game_duration_s"].median(), 1),
            _f(g["decisions_pursuer"].mean(), 0), _f(cpu_p.median(), 2), _f(cpu_p.sum(min_count=1), 1),
            _f(1e3 * cpu_p.sum(min_count=1) / dec_p if dec_p else math.nan, 1), f"{_f(p50, 1)} / {_f(p99, 1)}",
            _f(1e3 * g["solve_s_total_pursuer"].sum() / dec_p if dec_p else math.nan, 1),
            _f(1e3 * cpu_e.sum(min_count=1) / dec_e if dec_e else math.nan, 1),
        ])  # fmt: skip
    return head, rows


def _per_group_values(games: Any, column: str, s: Section | None = None) -> dict[tuple[str, str], Any]:
    if games.empty or column not in games:
        return {}
    out = {k: g[column] for k, g in games[games["game_winner"] != "void"].groupby(["mission", "variant"], sort=True)}
    return dict(sorted(out.items(), key=lambda kv: s.rank(kv[0]))) if s is not None else out


def fleet_agreement(sections: Sequence[Section]) -> tuple[list[str], list[list[str]]] | None:
    """Compare sections whose games share (mission, variant, seed) keys but were flown on different fleets."""
    by_fleet: dict[str, Any] = {}
    import pandas as pd

    for s in sections:
        if s.games.empty or "fleet" not in s.games:
            continue
        for fleet, g in s.games.groupby("fleet"):
            by_fleet[str(fleet)] = pd.concat([by_fleet[fleet], g]) if fleet in by_fleet else g
    if "sitl" not in by_fleet or "direct" not in by_fleet:
        return None
    a, b = by_fleet["direct"], by_fleet["sitl"]
    keys = ["mission", "variant", "seed"]
    common = a[keys].drop_duplicates().merge(b[keys].drop_duplicates(), on=keys)
    if common.empty:
        return None
    a = a.merge(common, on=keys)
    b = b.merge(common, on=keys)
    head = ["mission", "variant", "seeds", "metric", "direct", "sitl", "|difference|", "tolerance", "agrees"]
    rows = []
    for (mission, variant), ga in a.groupby(["mission", "variant"]):
        gb = b[(b["mission"] == mission) & (b["variant"] == variant)]
        n = int(common[(common["mission"] == mission) & (common["variant"] == variant)].shape[0])
        metrics = {
            "capture_rate": (float(ga["captured"].mean()), float(gb["captured"].mean())),
            "time_point_share_pursuer": (float(ga["time_point_share_pursuer"].mean()), float(gb["time_point_share_pursuer"].mean())),
            "closest_approach_m": (float(ga["closest_approach_m"].median()), float(gb["closest_approach_m"].median())),
        }
        for metric, (x, y) in metrics.items():
            d = abs(x - y)
            tol = AGREEMENT_TOLERANCES[metric]
            rows.append([mission, variant, str(n), metric, _f(x, 3), _f(y, 3), _f(d, 3), _f(tol, 2),
                         "yes" if d <= tol else "NO"])  # fmt: skip
    return head, rows


# ----------------------------------------------------------------------------------------------- figures
def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _label(key: tuple[str, str], multi_mission: bool) -> str:
    return f"{key[0]} / {key[1]}" if multi_mission else key[1]


def _ecdf_figure(values: Mapping[tuple[str, str], Any], title: str, xlabel: str, multi: bool,
                 totals: Mapping[tuple[str, str], int] | None = None) -> bytes:  # fmt: skip
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for key, series in values.items():
        v = np.sort(np.asarray(series.dropna(), dtype=float))
        n = totals.get(key, len(v)) if totals else len(v)
        label = f"{_label(key, multi)} ({len(v)}/{n})" if totals else f"{_label(key, multi)} (n={len(v)})"
        if len(v) == 0 or n == 0:
            ax.plot([], [], label=label)
            continue
        y = np.arange(1, len(v) + 1) / n
        ax.step(np.concatenate([[v[0]], v]), np.concatenate([[0.0], y]), where="post", label=label)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("share of games" if totals else "ECDF")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _rates_figure(summary: Mapping[str, Any], multi: bool) -> bytes:
    import matplotlib.pyplot as plt

    groups = summary.get("groups", [])
    metrics = [("pursuer_match_win", "pursuer match wins"), ("pursuer_game_win", "pursuer game wins"), ("capture", "games with a capture")]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(groups) + 3), 4.0))
    width = 0.8 / len(metrics)
    x = np.arange(len(groups))
    for j, (m, label) in enumerate(metrics):
        rate = np.array([g[f"{m}_rate"] for g in groups], dtype=float)
        ci = np.array([g[f"{m}_ci95"] for g in groups], dtype=float).reshape(-1, 2)
        err = np.maximum(0.0, np.vstack([np.nan_to_num(rate - ci[:, 0]), np.nan_to_num(ci[:, 1] - rate)]))
        ax.bar(x + (j - 1) * width, np.nan_to_num(rate), width, yerr=err, capsize=3, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels([_label((g["mission"], g["variant"]), multi) for g in groups], rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("rate (Wilson 95 % interval)")
    ax.set_title("Pursuer wins and captures per variant")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def section_figures(s: Section, summary: Mapping[str, Any], slug: str) -> list[_Figure]:
    games = s.games
    multi = games["mission"].nunique() > 1 if not games.empty else False
    figs = [_Figure(f"{slug}_rates", "Pursuer match wins, game wins and games with a capture, with Wilson 95 % intervals.",
                    _rates_figure(summary, multi))]  # fmt: skip
    if games.empty:
        return figs
    played = games[games["game_winner"] != "void"]
    totals = {k: len(g) for k, g in played.groupby(["mission", "variant"], sort=True)}
    figs.append(_Figure(f"{slug}_ttfc", "ECDF of the time to first capture over all games (a game without a capture never "
                        "reaches the curve: the curve ends at the capture rate).",
                        _ecdf_figure(_per_group_values(games, "time_to_first_capture_s", s), "Time to first capture",
                                     "game time to the first pursuer time-point, s", multi, totals)))  # fmt: skip
    figs.append(_Figure(f"{slug}_share", "ECDF of the pursuers' share of the time-points per game.",
                        _ecdf_figure(_per_group_values(games, "time_point_share_pursuer", s), "Pursuer time-point share",
                                     "share of the game's time-points", multi)))  # fmt: skip
    figs.append(_Figure(f"{slug}_closest", "ECDF of the closest approach per game (closest pursuer, referee updates at "
                        "the control rate, judged from truth).",
                        _ecdf_figure(_per_group_values(games, "closest_approach_m", s), "Closest approach", "m", multi)))  # fmt: skip
    solve_col = "cpu_ms_p50_pursuer" if "cpu_ms_p50_pursuer" in games and games["cpu_ms_p50_pursuer"].notna().any() else "solve_ms_p50_pursuer"
    what = "CPU time (time.process_time around decide)" if solve_col.startswith("cpu") else "wall time of decide() in its worker"
    figs.append(_Figure(f"{slug}_solve", f"ECDF of the pursuer's median decision time per game ({what}).",
                        _ecdf_figure(_per_group_values(games, solve_col, s), "Pursuer decision time (per-game p50)",
                                     "ms", multi)))  # fmt: skip
    return figs


# ----------------------------------------------------------------------------------------------- output
def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(out)


def _html_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


_CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}th,td{border:1px solid #ccc;padding:3px 6px;text-align:right}
th{background:#f0f0f0}td:first-child,td:nth-child(2){text-align:left}img{max-width:100%}pre{background:#f6f6f6;
padding:.6em;overflow-x:auto;font-size:12px}figure{margin:1em 0}figcaption{font-size:13px;color:#555}"""


def render_report(sections: Sequence[Section], out_dir: str | Path, *, title: str = "sitl-peg campaign report",
                  command_line: Sequence[str] = ()) -> dict[str, Path]:  # fmt: skip
    """Write ``report.html``, ``report.md`` and ``figures/*.png`` into ``out_dir``; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    md: list[str] = [f"# {title}", ""]
    hb: list[str] = [f"<h1>{html.escape(title)}</h1>"]
    if command_line:
        cmd = " ".join(command_line)
        md += ["Generated by:", "", f"    {cmd}", ""]
        hb.append(f"<p>Generated by:</p><pre>{html.escape(cmd)}</pre>")
    for s in sections:
        slug = _slug(s.name)
        summary = summarise(s.matches, s.games)
        summary["groups"].sort(key=lambda g: s.rank((g["mission"], g["variant"])))
        md += [f"## {s.name}", ""]
        hb.append(f"<h2>{html.escape(s.name)}</h2>")
        for text in (s.question, s.description):
            if text:
                md += [text, ""]
                hb.append(f"<p>{html.escape(text)}</p>")
        n_err = int((s.matches["status"] == "error").sum()) if not s.matches.empty else 0
        seeds = sorted(int(x) for x in s.matches["seed"].unique()) if not s.matches.empty else []
        facts = (f"{len(s.matches)} matches ({n_err} failed), {len(s.games)} games, seeds {_seed_text(seeds)}. "
                 "Starts = distinct start positions (seed, set): every game of a set restarts from the set's positions, "
                 "so games of one set are not independent draws; rates per game treat them as if they were.")  # fmt: skip
        md += [facts, ""]
        hb.append(f"<p>{html.escape(facts)}</p>")
        for head, rows, caption in (
            (*group_table(summary), "Outcomes per variant"),
            (*solver_cost_table(s.games, s), "Solver cost per game"),
        ):
            md += [f"### {caption}", "", _md_table(head, rows), ""]
            hb += [f"<h3>{html.escape(caption)}</h3>", _html_table(head, rows)]
        for f in section_figures(s, summary, slug):
            (fig_dir / f"{f.name}.png").write_bytes(f.png)
            md += [f"![{f.caption}](figures/{f.name}.png)", "", f"*{f.caption}*", ""]
            b64 = base64.b64encode(f.png).decode("ascii")
            hb.append(f'<figure><img alt="{html.escape(f.name)}" src="data:image/png;base64,{b64}">'
                      f"<figcaption>{html.escape(f.caption)}</figcaption></figure>")  # fmt: skip
        if n_err:
            errs = s.matches[s.matches["status"] == "error"][["match_id", "error"]].values.tolist()
            md += ["### Failed matches", "", _md_table(["match", "error"], errs), ""]
            hb += ["<h3>Failed matches</h3>", _html_table(["match", "error"], errs)]
        md += ["### How these results were produced", ""]
        hb.append("<h3>How these results were produced</h3>")
        for r in s.runs:
            cmd = " ".join(r.get("command_line", []))
            line = (f"{r.get('started_utc', '?')}: `{cmd}` ({r.get('executor', '?')} x{r.get('workers', '?')}, "
                    f"{r.get('ran', 0)} matches in {_f(r.get('wall_s'), 0)} s)")  # fmt: skip
            md += [f"- {line}"]
            hb.append(f"<p>{html.escape(line)}</p>")
        if s.runs:
            versions = s.runs[-1].get("software_versions", {})
            vtext = ", ".join(f"{k} {v}" for k, v in sorted(versions.items()))
            md += ["", f"Software: {vtext}", ""]
            hb.append(f"<p>Software: {html.escape(vtext)}</p>")
        if s.campaign_toml:
            md += ["Campaign file:", "", "```toml", s.campaign_toml.rstrip(), "```", ""]
            hb.append(f"<details><summary>Campaign file</summary><pre>{html.escape(s.campaign_toml)}</pre></details>")
    agreement = fleet_agreement(sections)
    if agreement is not None:
        tol = ", ".join(f"{k} {v}" for k, v in AGREEMENT_TOLERANCES.items())
        md += ["## Fleet agreement (SITL vs direct, same seeds)", "", f"Tolerances (absolute): {tol}.", "", _md_table(*agreement), ""]
        hb += ["<h2>Fleet agreement (SITL vs direct, same seeds)</h2>", f"<p>Tolerances (absolute): {html.escape(tol)}.</p>",
               _html_table(*agreement)]  # fmt: skip
    md_path, html_path = out / "report.md", out / "report.html"
    md_path.write_text("\n".join(md) + "\n", encoding="utf-8")
    html_path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                         f"<style>{_CSS}</style></head><body>{''.join(hb)}</body></html>\n", encoding="utf-8")  # fmt: skip
    return {"html": html_path, "markdown": md_path, "figures": fig_dir}


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return "none"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(map(str, seeds))


def load_section(results_dir: str | Path) -> Section:
    """A results folder as a report section (its tables rebuilt from the per-match records)."""
    import tomllib

    d = Path(results_dir)
    store = ResultStore(d)
    matches, games = store.tables()
    text = (d / "campaign.toml").read_text(encoding="utf-8") if (d / "campaign.toml").exists() else ""
    name, question, description = d.name, "", ""
    if text:
        try:
            c = tomllib.loads(text).get("campaign", {})
            name = str(c.get("name", name)) + ("" if d.name == c.get("name") else f" ({d.name})")
            question, description = str(c.get("question", "")), str(c.get("description", ""))
        except tomllib.TOMLDecodeError:
            pass
    order: list[tuple[str, str]] = []
    if text:
        try:
            doc = tomllib.loads(text)
            labels = [str(m.get("name") or Path(str(m.get("file", ""))).stem) for m in doc.get("missions", [])]
            for v in doc.get("variants", []):
                only = v.get("missions") or labels
                order += [(lab, str(v.get("name"))) for lab in labels if lab in only]
            order.sort(key=lambda mv: labels.index(mv[0]) if mv[0] in labels else len(labels))
        except (tomllib.TOMLDecodeError, AttributeError, TypeError):
            order = []
    return Section(name, matches, games, question, description, store.runs(), text, order)


def build_report(dirs: Sequence[str | Path], out_dir: str | Path, *, title: str | None = None,
                 command_line: Sequence[str] = ()) -> dict[str, Path]:  # fmt: skip
    sections = [load_section(d) for d in dirs]
    paths = render_report(sections, out_dir, title=title or "sitl-peg campaign report", command_line=command_line)
    summaries = {s.name: summarise(s.matches, s.games) for s in sections}
    (Path(out_dir) / "summary.json").write_text(json.dumps(summaries, indent=2, default=float), encoding="utf-8")
    return paths


__all__ = ["AGREEMENT_TOLERANCES", "Section", "build_report", "fleet_agreement", "group_table", "load_section",
           "render_report", "solver_cost_table", "wilson_interval"]  # fmt: skip
