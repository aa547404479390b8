"""Campaign files (TOML): which missions, which guidance variants, which seeds, how to fly and what to record.

:func:`load_campaign` validates everything before anything starts: the campaign's own fields, every mission file,
and every (mission, variant) combination through the mission loader (which builds every guidance once), so a bad
guidance parameter in a variant is reported with the campaign file, the field and the reason. Every problem raises
:class:`CampaignError` (``source``, ``field``, ``reason``).

Schema (``*`` = required; the rest defaults as shown)::

    [campaign]    name* (letters, digits, '_', '-', '.'), description = "", question = "" (the report's heading),
                  fleet = "direct" | "sitl" (both in lockstep), speed_factor = "max" | sim seconds per wall second,
                  compute_latency_s = 0.02 | "mission" (every mission's [rates] compute_latency_s; a fixed latency
                  makes a direct-fleet match deterministic per seed),
                  guidance_time_budget_s = 10.0 | "mission" (replaces time_budget_s in every guidance that takes it:
                  with a fixed compute latency the budget is only a guard, on the deciding thread's CPU time in
                  lockstep; the guidance's iteration limits bound the work),
                  record = "chosen" | "results" | "all" (MCAP logs: of the record_seeds' matches, none, every match),
                  record_seeds = [first report seed]
    [seeds]       report* = [s, ...] | {first = s, count = n}  (the seeds the report is built on),
                  held_back = [] | {first, count}  (kept for review after the campaign is built; disjoint from report)
    [[missions]]  file* (relative to the campaign file, then missions/), name = the mission's name (the label),
                  overrides = {"field.path" = value, ...} (as Mission.with_overrides)
    [[variants]]  name*, description = "", missions = [labels] (default: every mission),
                  [variants.pursuer] / [variants.evader]: every vehicle of that role: with ``kind`` the whole guidance
                  table is replaced, without it the keys are set in the mission's table,
                  [variants.overrides] {"field.path" = value} applied last (e.g. "vehicles[1].guidance.level_k")

A match is one (mission label, variant, seed) key; its row never depends on the executor or the worker count.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sitl_peg.mission import MISSIONS_DIR, REPO_ROOT, Mission, MissionError, load_mission
from sitl_peg.settings import REQUIRED, FileError, TableReader, read_toml_file
from sitl_peg.vocabulary import Role

CAMPAIGNS_DIR = MISSIONS_DIR / "campaigns"
FLEETS: tuple[str, ...] = ("direct", "sitl")
RECORD_MODES: tuple[str, ...] = ("chosen", "results", "all")
SEED_SETS: tuple[str, ...] = ("report", "held_back", "all")
DEFAULT_COMPUTE_LATENCY_S = 0.02  # a target onboard computer: every plan takes effect 20 ms after its observation
DEFAULT_GUIDANCE_TIME_BUDGET_S = 10.0

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


class CampaignError(FileError):
    """A wrong campaign: ``source`` (file), ``field`` (path such as ``variants[1].pursuer.level_k``), ``reason``."""


@dataclass(frozen=True)
class MissionEntry:
    label: str
    file: Path
    overrides: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Variant:
    name: str
    description: str = ""
    missions: tuple[str, ...] | None = None  # labels; None = every mission
    role_guidance: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # role value -> table
    overrides: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class MatchKey:
    """One match of a campaign; ``id`` names its result file."""

    mission: str
    variant: str
    seed: int

    @property
    def id(self) -> str:
        return f"{self.mission}__{self.variant}__s{self.seed}"


@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    question: str
    fleet: str
    speed_factor: float  # math.inf = max
    compute_latency_s: float | None  # None: the missions' own
    guidance_time_budget_s: float | None  # None: the missions' own
    record: str
    record_seeds: tuple[int, ...]
    report_seeds: tuple[int, ...]
    held_back_seeds: tuple[int, ...]
    missions: tuple[MissionEntry, ...]
    variants: tuple[Variant, ...]
    source: str = "<mapping>"
    source_text: str = ""
    #: (mission label, variant name) -> the validated mission with the variant applied (seed set per match)
    resolved: Mapping[tuple[str, str], Mission] = field(default_factory=dict, compare=False, repr=False)

    def seeds(self, which: str = "report") -> tuple[int, ...]:
        if which == "report":
            return self.report_seeds
        if which == "held_back":
            return self.held_back_seeds
        if which == "all":
            return self.report_seeds + self.held_back_seeds
        raise ValueError(f"seed set must be one of {', '.join(SEED_SETS)}, got {which!r}")

    def pairs(self) -> list[tuple[str, str]]:
        """(mission label, variant name) in file order."""
        return list(self.resolved)

    def keys(self, which: str = "report") -> list[MatchKey]:
        """Every match, ordered by seed, then mission, then variant (the first matches cover every variant)."""
        return [MatchKey(m, v, s) for s in self.seeds(which) for (m, v) in self.pairs()]

    def records(self, key: MatchKey) -> bool:
        """Whether this match writes a full MCAP log."""
        if self.record == "all":
            return True
        return self.record == "chosen" and key.seed in self.record_seeds

    def mission_for(self, key: MatchKey) -> Mission:
        return self.resolved[(key.mission, key.variant)].with_overrides(seed=key.seed)


# ----------------------------------------------------------------------------------------------- reading
class _T(TableReader):
    """One campaign table being read (errors are CampaignError)."""

    error = CampaignError

    def seconds_or(self, key: str, default: Any, word: str, *, hi: float) -> float | None:
        """A number of seconds in (0, hi], or ``word`` (-> None)."""
        v = self.raw(key, default)
        if v == word:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(key, f"must be a number of seconds or {word!r}, got {v!r}")
        if not 0 <= v <= hi:
            raise self.fail(key, f"must be in [0, {hi}] s, got {v!r}")
        return float(v)


def _name(t: _T, key: str, default: Any = REQUIRED) -> str:
    v = t.string(key, default)
    if not _NAME_RE.fullmatch(v):
        raise t.fail(key, f"must be letters, digits, '_', '-' or '.' (it names files), got {v!r}")
    return v


def _seed_list(t: _T, key: str, default: Any = REQUIRED) -> tuple[int, ...]:
    v = t.raw(key, default)
    path = f"{t.path}.{key}"
    if isinstance(v, Mapping):
        st = _T(v, path, t.source)
        first, count = st.raw("first"), st.raw("count")
        st.done()
        for name, x, lo in (("first", first, 0), ("count", count, 1)):
            if isinstance(x, bool) or not isinstance(x, int) or x < lo:
                raise st.fail(name, f"must be an integer >= {lo}, got {x!r}")
        return tuple(range(first, first + count))
    if not isinstance(v, list):
        raise t.fail(key, f"must be a list of seeds or {{first = s, count = n}}, got {v!r}")
    out: list[int] = []
    for i, s in enumerate(v):
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise CampaignError(t.source, f"{path}[{i}]", f"a seed must be an integer >= 0, got {s!r}")
        if s in out:
            raise CampaignError(t.source, f"{path}[{i}]", f"duplicate seed {s}")
        out.append(s)
    return tuple(out)


def _overrides(t: _T, key: str) -> dict[str, Any]:
    v = t.raw(key, {})
    if not isinstance(v, Mapping):
        raise t.fail(key, f"must be a table of field paths, got {v!r}")
    for path in v:
        if not isinstance(path, str) or not path:
            raise t.fail(key, f"field paths must be non-empty strings, got {path!r}")
    return dict(v)


def _mission_file(name: str, base: Path) -> Path | None:
    p = Path(name)
    candidates = [p] if p.is_absolute() else [base / p, MISSIONS_DIR / p, REPO_ROOT / p]
    return next((c.resolve() for c in candidates if c.is_file()), None)


def parse_campaign(data: Mapping[str, Any], *, source: str = "<mapping>", base_dir: Path | None = None,
                   source_text: str = "", resolve: bool = True) -> Campaign:  # fmt: skip
    """Validate a TOML-shaped mapping into a :class:`Campaign`; ``resolve`` also loads and checks every mission
    with every variant applied (and builds every guidance once)."""
    base = Path(base_dir) if base_dir is not None else CAMPAIGNS_DIR
    top = _T(data, "", source)
    c = top.table("campaign")
    name = _name(c, "name")
    description = c.string("description", "")
    question = c.string("question", "")
    fleet = c.string("fleet", "direct", choices=FLEETS)
    sf_raw = c.raw("speed_factor", "max")
    if sf_raw == "max":
        speed_factor = math.inf
    elif isinstance(sf_raw, bool) or not isinstance(sf_raw, (int, float)) or not (math.isfinite(sf_raw) and sf_raw > 0):
        raise c.fail("speed_factor", f"must be 'max' or a number > 0, got {sf_raw!r}")
    else:
        speed_factor = float(sf_raw)
    latency = c.seconds_or("compute_latency_s", DEFAULT_COMPUTE_LATENCY_S, "mission", hi=10.0)
    budget = c.seconds_or("guidance_time_budget_s", DEFAULT_GUIDANCE_TIME_BUDGET_S, "mission", hi=3600.0)
    if budget is not None and budget <= 0:
        raise c.fail("guidance_time_budget_s", f"must be > 0 s, got {budget!r}")
    record = c.string("record", "chosen", choices=RECORD_MODES)
    s = top.table("seeds")
    report = _seed_list(s, "report")
    held_back = _seed_list(s, "held_back", [])
    s.done()
    both = sorted(set(report) & set(held_back))
    if both:
        raise s.fail("held_back", f"seeds {both} are also report seeds: held-back seeds must be disjoint")
    record_seeds = _seed_list(c, "record_seeds", [report[0]])
    c.done()

    raw_missions = top.raw("missions")
    if not isinstance(raw_missions, list) or not raw_missions:
        raise CampaignError(source, "missions", "must be a non-empty array of tables ([[missions]])")
    missions: list[MissionEntry] = []
    loaded: dict[str, Mission] = {}
    for i, raw in enumerate(raw_missions):
        mt = _T(raw, f"missions[{i}]", source)
        file_name = mt.string("file")
        path = _mission_file(file_name, base)
        if path is None:
            raise mt.fail("file", f"mission file {file_name!r} not found (relative to {base}, then {MISSIONS_DIR})")
        label_default: Any = path.stem
        if resolve:
            try:
                loaded_m = load_mission(path, check_guidance=False)
            except MissionError as exc:
                raise CampaignError(source, f"missions[{i}].file", str(exc)) from None
            label_default = loaded_m.name
        label = _name(mt, "name", label_default)
        overrides = _overrides(mt, "overrides")
        mt.done()
        if any(m.label == label for m in missions):
            raise mt.fail("name", f"duplicate mission label {label!r}")
        missions.append(MissionEntry(label, path, overrides))
        if resolve:
            loaded[label] = loaded_m

    raw_variants = top.raw("variants")
    if not isinstance(raw_variants, list) or not raw_variants:
        raise CampaignError(source, "variants", "must be a non-empty array of tables ([[variants]])")
    labels = [m.label for m in missions]
    variants: list[Variant] = []
    for i, raw in enumerate(raw_variants):
        vt = _T(raw, f"variants[{i}]", source)
        vname = _name(vt, "name")
        if any(v.name == vname for v in variants):
            raise vt.fail("name", f"duplicate variant name {vname!r}")
        vdesc = vt.string("description", "")
        only = vt.raw("missions", None)
        if only is not None:
            if not isinstance(only, list) or not only or not all(isinstance(x, str) for x in only):
                raise vt.fail("missions", f"must be a non-empty list of mission labels, got {only!r}")
            for j, lab in enumerate(only):
                if lab not in labels:
                    raise CampaignError(source, f"variants[{i}].missions[{j}]", f"unknown mission label {lab!r}; known: {labels}")
            only = tuple(only)
        roles: dict[str, dict[str, Any]] = {}
        for role in Role:
            table = vt.raw(role.value, None)
            if table is None:
                continue
            if not isinstance(table, Mapping):
                raise vt.fail(role.value, f"must be a guidance table, got {table!r}")
            if "kind" in table and (not isinstance(table["kind"], str) or not table["kind"]):
                raise CampaignError(source, f"variants[{i}].{role.value}.kind", f"must be a non-empty string, got {table['kind']!r}")
            roles[role.value] = dict(table)
        overrides = _overrides(vt, "overrides")
        vt.done()
        variants.append(Variant(vname, vdesc, only, roles, overrides))
    top.done()

    campaign = Campaign(
        name=name, description=description, question=question, fleet=fleet, speed_factor=speed_factor,
        compute_latency_s=latency, guidance_time_budget_s=budget, record=record, record_seeds=record_seeds,
        report_seeds=report, held_back_seeds=held_back, missions=tuple(missions), variants=tuple(variants),
        source=source, source_text=source_text,
    )  # fmt: skip
    if not resolve:
        return campaign
    resolved: dict[tuple[str, str], Mission] = {}
    for entry in missions:
        for j, v in enumerate(variants):
            if v.missions is not None and entry.label not in v.missions:
                continue
            resolved[(entry.label, v.name)] = _resolve(campaign, entry, loaded[entry.label], v, j)
    object.__setattr__(campaign, "resolved", resolved)
    return campaign


def variant_values(campaign: Campaign, mission: Mission, variant: Variant) -> dict[str, Any]:
    """The field-path overrides that turn the mission into this variant (latency, guidance tables, budgets)."""
    values: dict[str, Any] = {}
    if campaign.compute_latency_s is not None:
        values["rates.compute_latency_s"] = campaign.compute_latency_s
    for i, v in enumerate(mission.vehicles):
        table = variant.role_guidance.get(v.role.value)
        if table is None:
            continue
        if "kind" in table:
            values[f"vehicles[{i}].guidance"] = dict(table)
        else:
            for k, val in table.items():
                values[f"vehicles[{i}].guidance.{k}"] = val
    values.update(variant.overrides)
    return values


def _takes_time_budget(kind: str, role: Role, params: Mapping[str, Any], mission: Mission, vehicle: Any) -> bool:
    from sitl_peg.guidance import GuidanceConfigError, build_guidance

    try:
        build_guidance(kind, role, {**params, "time_budget_s": 1.0}, vehicle.airframe, mission.volume, name=vehicle.name)
    except GuidanceConfigError as exc:
        return exc.field != "time_budget_s"
    except (ValueError, TypeError, KeyError):
        return True  # another problem: the mission loader reports it
    return True


def _resolve(campaign: Campaign, entry: MissionEntry, base: Mission, variant: Variant, index: int) -> Mission:
    where = f"variants[{index}] ({variant.name}) on missions ({entry.label})"
    try:
        m = base.with_overrides(values=dict(entry.overrides)) if entry.overrides else base
    except MissionError as exc:
        raise CampaignError(campaign.source, f"missions ({entry.label}).overrides", exc.reason if exc.field else str(exc)) from None
    try:
        values = variant_values(campaign, m, variant)
        m = m.with_overrides(values=values)
        if campaign.guidance_time_budget_s is not None:
            budget: dict[str, Any] = {}
            for i, v in enumerate(m.vehicles):
                if "time_budget_s" in v.guidance.params or _takes_time_budget(v.guidance.kind, v.role, v.guidance.params_dict(), m, v):
                    budget[f"vehicles[{i}].guidance.time_budget_s"] = campaign.guidance_time_budget_s
            if budget:
                m = m.with_overrides(values=budget)
    except MissionError as exc:
        raise CampaignError(campaign.source, f"{where}: {exc.field}" if exc.field else where, exc.reason) from None
    return m


def load_campaign(path: str | Path, *, resolve: bool = True) -> Campaign:
    """Read and validate a campaign file (see the module docstring)."""
    p = Path(path)
    source = str(p)
    data, text = read_toml_file(p, CampaignError, "campaign file")
    return parse_campaign(data, source=source, base_dir=p.resolve().parent, source_text=text, resolve=resolve)
