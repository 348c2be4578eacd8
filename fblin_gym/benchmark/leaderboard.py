"""Leaderboards rendered from result records (``fblin-gym leaderboard``).

Every number on the leaderboard pages comes from a result record in
``leaderboards/results/`` (written by ``baselines/run_all.py``); nothing is typed by hand.
:func:`render` turns the records into ``README.md`` (overview, submission guide) and one
page per environment (full table and per-entry provenance).  Rendering is deterministic:
the same records give byte-identical pages (records are ordered by file name, rows by
rank then label, and no clock is read).

Rows and ranking
----------------
* Records of the same environment, protocol and ``agent["group"]`` (the training seeds of
  one RL configuration) form one row showing mean ± sample standard deviation (ddof=1)
  over the seeds.  A record without a group is a row of its own.
* Rows are ranked by the mean ``D_tot`` of the scoring band (lower is better).  A row is
  flagged, and listed unranked after every row that is not, when (:data:`RANKING_RULES`)

  - its (mean) linear-dynamics deviation exceeds :data:`LINEAR_DYNAMICS_TOLERANCE_DB`: it
    does not preserve the target dynamics (an agent could lower ``D_tot`` merely by
    suppressing the output);
  - it clips more than :data:`MAX_CLIPPED_PCT` % of its samples at the action bound, or its
    effort ratio RMS(u)/RMS(v) exceeds :data:`MAX_EFFORT_RATIO`: chattering at the bound is
    not linearisation, however linear the sampled output looks;
  - an episode left the safe range (``metrics.terminated``): the figures cover only the
    samples before it.
* Every value taken from a record is escaped for Markdown and HTML before it is put on a
  page, and page file names come from a sanitised id (:func:`page_name`).
* Protocols are never mixed in one table (``thesis`` first, then ``quick``).

Reproduction check
------------------
Leaderboard records use the thesis protocol (minutes per agent), so each record also
holds a ``quick_check`` block: the protocol dict and the :func:`quick_check_values` of a
quick-protocol evaluation of the same agent, configuration and seed, made by
``run_all`` at the same time.  The evaluation is deterministic (seeded noise and phases,
deterministic agents), so re-running the quick protocol must reproduce those values up to
floating-point round-off; :func:`compare_quick_check` reports any difference beyond that.
"""

from __future__ import annotations

import json
import math
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from .._atomic import atomic_output
from ..envs.registration import env_name
from .metrics import get_metric, view
from .results import RESULT_FORMAT, read_json

__all__ = ["LINEAR_DYNAMICS_TOLERANCE_DB", "MAX_CLIPPED_PCT", "MAX_EFFORT_RATIO",
           "QUICK_CHECK_FIELDS", "RANKING_RULES", "REQUIRED_FIELDS", "Row",
           "compare_quick_check", "get_field", "group_rows", "load_records",
           "page_name", "quick_check_values", "render", "validate_record", "write_pages"]

LINEAR_DYNAMICS_TOLERANCE_DB = 3.0
"""Largest linear-dynamics deviation [dB] of an entry that preserves the target dynamics."""

MAX_CLIPPED_PCT = 1.0
"""Largest share [%] of samples clipped at the action bound of a ranked entry."""

MAX_EFFORT_RATIO = 10.0
"""Largest effort ratio RMS(u)/RMS(v) of a ranked entry."""

RANKING_RULES = (
    f"linear-dynamics deviation above {LINEAR_DYNAMICS_TOLERANCE_DB:g} dB (the closed loop "
    "does not preserve the target dynamics: D_tot alone could be gamed by suppressing the "
    "output)",
    f"more than {MAX_CLIPPED_PCT:g} % of the samples clipped at the action bound, or an "
    f"effort ratio RMS(u)/RMS(v) above {MAX_EFFORT_RATIO:g} (chattering at the bound is not "
    "linearisation)",
    "an episode left the safe range (unsafe: the figures cover only the samples before it)",
)
"""The rules under which an entry is flagged and not ranked (stated on the overview)."""

_REQUIRED_HEAD = ("format", "version", "env_id", "agent.name", "agent.config", "protocol.name",
                  "protocol.n_realisations", "protocol.n_periods", "protocol.seed",
                  "protocol.band")
_REQUIRED_TAIL = ("provenance.git_commit", "provenance.date", "provenance.versions",
                  "provenance.command", "quick_check.protocol", "quick_check.values")


def _required_fields() -> tuple:
    return (*_REQUIRED_HEAD, *(m.path for m in view("required")), *_REQUIRED_TAIL)


def _nullable_fields() -> frozenset:
    # may be None: no git checkout; a metric the registry marks nullable (a detection set
    # with no line in the band, a signal metric that cannot be computed: a zero reference)
    return frozenset({"provenance.git_commit",
                      *(m.path for m in view("required") if m.nullable)})


def _quick_check_fields() -> tuple:
    return tuple(m.path for m in view("quick_check"))


REQUIRED_FIELDS = _required_fields()
"""Dotted paths every leaderboard record must hold (the ``required`` metrics of
:mod:`fblin_gym.benchmark.metrics` among them, as registered at import)."""

QUICK_CHECK_FIELDS = _quick_check_fields()
"""Deterministic quantities compared by the reproduction check (no timings): the
``quick_check`` metrics of :mod:`fblin_gym.benchmark.metrics`, as registered at import."""

_LDD = get_metric("linear_dynamics_deviation_db").path
_DTOT = get_metric("d_tot").path
_EFFORT = get_metric("effort_rms_ratio").path
_CLIPPED = get_metric("clipped_pct").path
_TERMINATED = get_metric("terminated").path
_N_TOP = 5
_PROTOCOL_ORDER = ("thesis", "quick")
_FLAG = "⚠"
_MISSING = object()


def page_name(env_id: str) -> str:
    """Sanitised page file name of an id: letters, digits, ``.``, ``-``, ``_`` only."""
    stem = "".join(c if c.isascii() and (c.isalnum() or c in "-_.") else "_"
                   for c in env_name(env_id)).lstrip(".") or "env"
    return f"{stem[:100]}.md"


def _esc(text) -> str:
    """A record value as safe Markdown/HTML text: one line, HTML and table syntax escaped."""
    import html

    t = " ".join(str(text).split())  # no newlines: no injected headings or rows
    t = html.escape(t, quote=True)
    for ch in "\\|[]*_#`":
        t = t.replace(ch, "\\" + ch)
    return t


def _code(text) -> str:
    """A record value in code type: ``<code>`` around the escaped text.

    Not a Markdown code span: its content is literal, so a ``|`` would split a table cell
    and ``<script`` would stay on the page.
    """
    return f"<code>{_esc(text)}</code>"


def get_field(record: Mapping, path: str, default=_MISSING):
    """Value at a dotted ``path`` of a record (``KeyError`` naming the path if absent)."""
    node = record
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            if default is _MISSING:
                raise KeyError(path)
            return default
        node = node[part]
    return node


def validate_record(record, where: str = "record") -> None:
    """Raise ``ValueError`` naming ``where`` if ``record`` lacks a :data:`REQUIRED_FIELDS` entry.

    Parameters
    ----------
    record : dict
    where : str
        Name used in the message (the file).
    """
    if not isinstance(record, Mapping):
        raise ValueError(f"{where}: a result record must be a JSON object, got "
                         f"{type(record).__name__}")
    if record.get("format") != RESULT_FORMAT["format"]:
        raise ValueError(f"{where}: expected format {RESULT_FORMAT['format']!r}, found "
                         f"{record.get('format')!r}")
    if record.get("version") != RESULT_FORMAT["version"]:
        raise ValueError(f"{where}: unsupported record version {record.get('version')!r} "
                         f"(this fblin_gym reads version {RESULT_FORMAT['version']})")
    missing, absent = [], object()
    unsafe_no_summary = (get_field(record, _TERMINATED, False) is True
                         and record.get("summary") is None)
    nullable = _nullable_fields()
    for p in _required_fields():
        if unsafe_no_summary and p.startswith("summary."):
            continue  # an unsafe run too short for a distortion analysis
        v = get_field(record, p, absent)
        if v is absent or (v is None and p not in nullable):
            missing.append(p)
    if missing:
        raise ValueError(f"{where}: missing required field(s) {missing} (see the "
                         "'What a record must contain' section of leaderboards/README.md)")
    for p in ((_DTOT, _LDD) if not unsafe_no_summary else ()):
        v = get_field(record, p)
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"{where}: {p} must be a finite number, got {v!r}")
    if not isinstance(record.get("env_id"), str):
        raise ValueError(f"{where}: env_id must be a string")
    proto = record["protocol"]
    for k in ("n_realisations", "n_periods", "seed"):
        v = proto.get(k)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{where}: protocol.{k} must be an integer, got {v!r}")
    band = proto.get("band")
    if not (isinstance(band, list | tuple) and len(band) == 2
            and all(isinstance(b, int | float) and not isinstance(b, bool)
                    and math.isfinite(b) for b in band)):
        raise ValueError(f"{where}: protocol.band must be two numbers, got {band!r}")
    w = record.get("wall_seconds")
    if w is not None and (isinstance(w, bool) or not isinstance(w, int | float)):
        raise ValueError(f"{where}: wall_seconds must be a number, got {w!r}")


def load_records(folder) -> dict[str, dict]:
    """Read and validate every ``*.json`` result record in ``folder``.

    Parameters
    ----------
    folder : str or Path

    Returns
    -------
    dict
        File name → record, ordered by file name.

    Raises
    ------
    ValueError
        If the folder does not exist or a file is corrupt, foreign or incomplete (the
        message names the file).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"results folder {folder} does not exist")
    out = {}
    for path in sorted(folder.glob("*.json")):
        rec = read_json(path, expect_format=RESULT_FORMAT["format"])
        validate_record(rec, str(path))
        out[path.name] = rec
    return out


def quick_check_values(record: Mapping) -> dict:
    """The :data:`QUICK_CHECK_FIELDS` of a record (``None`` where absent or undefined)."""
    return {p: get_field(record, p, None) for p in _quick_check_fields()}


def compare_quick_check(expected: Mapping, record: Mapping, rtol: float = 1e-6,
                        atol: float = 1e-6) -> list[str]:
    """Differences between stored ``quick_check`` values and a fresh evaluation.

    Parameters
    ----------
    expected : dict
        ``record["quick_check"]["values"]`` of a committed record.
    record : dict
        Record of the re-evaluation (same agent, configuration and quick protocol).
    rtol, atol : float
        A value matches if ``|new − old| <= atol + rtol·|old|`` (dB, %, ratios).

    Returns
    -------
    list of str
        One message per mismatching field; empty if reproduced.
    """
    if rtol < 0 or atol < 0:
        raise ValueError(f"rtol and atol must be >= 0, got {rtol}, {atol}")
    new = quick_check_values(record)
    bad = []
    for p in _quick_check_fields():
        a, b = expected.get(p), new[p]
        if a is None or b is None:
            if (a is None) != (b is None):
                bad.append(f"{p}: stored {a!r}, reproduced {b!r}")
            continue
        if not abs(b - a) <= atol + rtol * abs(a):
            bad.append(f"{p}: stored {a!r}, reproduced {b!r} (diff {b - a:.3g})")
    return bad


# -- rows -------------------------------------------------------------------------------

_FLAG_LDD, _FLAG_EFFORT, _FLAG_UNSAFE = "lin.-dyn.", "effort", "unsafe"


@dataclass(frozen=True)
class Row:
    """One leaderboard row: a record, or the seeds of one grouped RL configuration.

    Attributes
    ----------
    env_id, protocol : str
    label : str
        Entry label (group name for grouped seeds).
    agent : str
    configuration : str
        Human-readable configuration (escaped Markdown: agent, ``key=value``, model file,
        environment overrides).
    files : tuple of str
        Record file names, ordered by training seed then name.
    stats : dict
        Column path → ``(mean, std, n)``; ``std`` is ``None`` for ``n == 1``; ``mean`` is
        ``None`` when no record defines the quantity.
    flags : tuple of str
        Why the row is not ranked (:data:`RANKING_RULES`): ``"lin.-dyn."``, ``"effort"``,
        ``"unsafe"``; empty for a ranked row.
    records : tuple of dict
    """

    env_id: str
    protocol: str
    label: str
    agent: str
    configuration: str
    files: tuple
    stats: dict
    flags: tuple
    records: tuple

    @property
    def flagged(self) -> bool:
        """Whether the row breaks a ranking rule (and is listed unranked)."""
        return bool(self.flags)

    @property
    def anchor(self) -> str:
        """HTML anchor of the row's provenance section."""
        return _slug(f"{self.label}-{self.protocol}")

    def sort_key(self):
        """Flagged rows last, then mean D_tot, then label."""
        d = self.stats[_DTOT][0]
        return (self.flagged, math.inf if d is None else d, self.label)


def _slug(text: str) -> str:
    return "".join(c if c.isascii() and c.isalnum() else "-" for c in text.lower()).strip("-")


def _label(record: Mapping, fname: str) -> str:
    return str(record["agent"].get("label") or Path(fname).stem.split("__")[-1])


def _config_without_seed(cfg: Mapping) -> dict:
    return {k: v for k, v in (cfg or {}).items() if k != "seed"}


def _model_name(model) -> str:
    p = Path(str(model))
    return p.parent.name if p.name == "model.zip" else p.name


def _kv(k, v) -> str:
    return f"{k}={v if isinstance(v, str) else json.dumps(v, default=str)}"


def _format_config(records: tuple) -> str:
    """Agent; ``key=value`` (seed excluded); model (common prefix for seed groups); overrides."""
    ag = records[0]["agent"]
    parts = [_code(_agent_name(records[0]))]
    parts += [_esc(_kv(k, v)) for k, v in sorted(_config_without_seed(ag.get("config")).items())]
    models = sorted({_model_name(r["agent"]["model"]) for r in records
                     if r["agent"].get("model")})
    if len(models) == 1:
        parts.append(f"model {_esc(models[0])}")
    elif models:
        lo, hi = models[0], models[-1]  # sorted: their common prefix is everyone's
        n = next((i for i, (a, b) in enumerate(zip(lo, hi, strict=False)) if a != b),
                 min(len(lo), len(hi)))
        parts.append(rf"models {_esc(lo[:n])}\* ({len(models)})")
    ov = records[0].get("env_overrides") or {}
    if ov:
        items = [_kv(k, v) if k != "plant" else "plant=" + str((v or {}).get("name", "custom"))
                 for k, v in sorted(ov.items())]
        parts.append("env " + _esc(", ".join(items)))
    return "; ".join(parts)


def _agent_name(record: Mapping) -> str:
    """The agent's own name (e.g. ``sb3-ppo``) if it reports one, else the registry name."""
    own = get_field(record, "agent.resolved_config.agent", None)
    return str(own) if own else str(record["agent"]["name"])


def _training_seed(record: Mapping):
    return get_field(record, "training.seed", None)


def _mean_std(values: list) -> tuple:
    vals = [float(v) for v in values if v is not None and not isinstance(v, bool)]
    if not vals:
        return (None, None, 0)
    n = len(vals)
    mean = math.fsum(vals) / n
    if n == 1:
        return (mean, None, 1)
    var = math.fsum((v - mean) ** 2 for v in vals) / (n - 1)
    return (mean, math.sqrt(var), n)


def _flags(stats: dict, records: tuple) -> tuple:
    flags = []
    ldd = stats[_LDD][0]
    if ldd is not None and ldd > LINEAR_DYNAMICS_TOLERANCE_DB:
        flags.append(_FLAG_LDD)
    clip, eff = stats[_CLIPPED][0], stats[_EFFORT][0]
    if (clip is not None and clip > MAX_CLIPPED_PCT) or (eff is not None
                                                        and eff > MAX_EFFORT_RATIO):
        flags.append(_FLAG_EFFORT)
    if any(get_field(r, _TERMINATED, False) for r in records):
        flags.append(_FLAG_UNSAFE)
    return tuple(flags)


def group_rows(records: Mapping[str, Mapping]) -> list[Row]:
    """Group records into leaderboard rows (seeds of one RL configuration share a row).

    Parameters
    ----------
    records : dict
        File name → validated record (as from :func:`load_records`).

    Returns
    -------
    list of Row
        Ordered by environment, protocol, then rank.
    """
    groups: dict[tuple, list] = {}
    for fname in sorted(records):
        rec = records[fname]
        grp = rec["agent"].get("group")
        key = (rec["env_id"], rec["protocol"]["name"],
               ("group", str(grp)) if grp else ("file", fname))
        groups.setdefault(key, []).append((fname, rec))
    rows = []
    for (env_id, proto, (kind, name)), members in groups.items():
        members.sort(key=lambda m: (_training_seed(m[1]) is None,
                                    _training_seed(m[1]) or 0, m[0]))
        recs = tuple(m[1] for m in members)
        first = recs[0]
        if kind == "group":
            agents = {r["agent"]["name"] for r in recs}
            configs = {json.dumps(_config_without_seed(r["agent"].get("config")),
                                  sort_keys=True) for r in recs}
            if len(agents) > 1 or len(configs) > 1:
                files = [m[0] for m in members]
                raise ValueError(f"records {files} share group {name!r} but differ in agent "
                                 f"or configuration ({sorted(agents)}, {sorted(configs)})")
        stats = {m.path: _mean_std([get_field(r, m.path, None) for r in recs])
                 for m in (*view("leaderboard"), *view("overview"))}
        stats[_TERMINATED] = (None, None, 0)
        rows.append(Row(env_id=env_id, protocol=proto,
                        label=name if kind == "group" else _label(first, name),
                        agent=_agent_name(first), configuration=_format_config(recs),
                        files=tuple(m[0] for m in members), stats=stats,
                        flags=_flags(stats, recs), records=recs))
    return sorted(rows, key=lambda r: (_env_order(r.env_id), _protocol_order(r.protocol),
                                       r.sort_key()))


def _env_order(env_id: str):
    from ..envs.registration import benchmark_ids

    bench = benchmark_ids()
    return (0, bench.index(env_id), env_id) if env_id in bench else (1, 0, env_id)


def _protocol_order(name: str):
    return (_PROTOCOL_ORDER.index(name), name) if name in _PROTOCOL_ORDER \
        else (len(_PROTOCOL_ORDER), name)


# -- formatting -------------------------------------------------------------------------


def _num(mean, std, fmt: str) -> str:
    if mean is None:
        return "n/a"
    s = format(mean, fmt)
    return s if std is None else f"{s} ± {format(std, fmt)}"


def _cell(text: str) -> str:
    """A table cell of already-escaped text (pipes of generated Markdown kept escaped)."""
    return str(text).replace("\n", " ")


def _steps(n) -> str:
    n = float(n)
    for div, unit in ((1e6, "M"), (1e3, "k")):
        if n >= div:
            return f"{n / div:.4g}{unit}"
    return f"{n:.4g}"


def _budget(row: Row) -> str:
    steps = sorted({get_field(r, "training.total_timesteps", None) for r in row.records}
                   - {None})
    steps = [s for s in steps if isinstance(s, int | float) and not isinstance(s, bool)]
    if not steps:
        return "—"
    return " / ".join(f"{_steps(s)} steps" for s in steps)


def _seeds(row: Row) -> str:
    seeds = [_training_seed(r) for r in row.records]
    if all(s is None for s in seeds):
        return "—"
    shown = ", ".join("?" if s is None else _esc(s) for s in seeds)
    return f"{len(seeds)} ({shown})"


def _commit(row: Row) -> str:
    out = []
    for r in row.records:
        p = r["provenance"]
        c = p.get("git_commit")
        text = "unknown" if not c else _esc(str(c)[:7]) + ("+dirty" if p.get("git_dirty")
                                                            else "")
        if text not in out:
            out.append(text)
    return ", ".join(out)


def _date(row: Row) -> str:
    dates = sorted({_esc(str(r["provenance"]["date"])[:10]) for r in row.records})
    return dates[0] if len(dates) == 1 else f"{dates[0]} … {dates[-1]}"


def _rank_cells(rows: list[Row]) -> list[str]:
    out, n = [], 0
    for r in rows:
        if r.flagged:
            out.append("—")
        else:
            n += 1
            out.append(str(n))
    return out


def _value_cells(row: Row, columns) -> list[str]:
    """Cells of the metrics ``columns`` (registry entries) of a row, flags appended."""
    cells = []
    for m in columns:
        path = m.path
        text = _num(row.stats[path][0], row.stats[path][1], m.fmt)
        if path == _LDD and _FLAG_LDD in row.flags:
            text += f" {_FLAG}"
        if path in (_EFFORT, _CLIPPED) and \
                _FLAG_EFFORT in row.flags:
            text += f" {_FLAG}"
        if path == _DTOT and _FLAG_UNSAFE in row.flags:
            text += f" {_FLAG} unsafe"
        cells.append(text)
    return cells


def _table(header: list[str], body: list[list[str]]) -> list[str]:
    numeric = {m.header for m in (*view("leaderboard"), *view("overview"))}
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join("---:" if h in numeric else "---" for h in header) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in body]
    return lines


def _protocol_heading(row: Row) -> str:
    rec = row.records[0]
    p = rec["protocol"]
    lo, hi = p["band"]
    text = (f"{_esc(p['name'])} protocol: R = {int(p['n_realisations'])} realisations × "
            f"P = {int(p['n_periods'])} periods, scoring band ({lo:g}, {hi:g}] Hz")
    if rec.get("kind") == "robustness":
        rp = p.get("robustness") or {}
        n = len(rec.get("plants") or [])
        text = (f"robustness protocol ({n} perturbed plants: {_esc(rp.get('n_random', '?'))} "
                f"drawn with seed {_esc(rp.get('seed', '?'))} and the corners; every figure "
                f"is the worst case over the plants), each plant on the " + text)
    return text


def _flag_note() -> str:
    rules = "; ".join(f"({i}) {r}" for i, r in enumerate(RANKING_RULES, 1))
    return (f"{_FLAG} not ranked, listed after the ranked entries, because of a ranking "
            f"rule: {rules}.")


def _full_header(columns) -> list[str]:
    return ["rank", "agent", "configuration", *[m.header for m in columns],
            "training budget", "seeds", "commit", "date"]


def _env_page(env_id: str, rows: list[Row]) -> str:
    out = [f"# {_esc(env_id)} — leaderboard", "",
           "_Generated by `fblin-gym leaderboard` from the result records in "
           "[`results/`](results/); do not edit by hand._", "",
           "Columns are defined in the [overview](README.md#columns). Mean ± sample standard "
           "deviation over training seeds for RL entries.", ""]
    columns = view("leaderboard")
    for proto in sorted({r.protocol for r in rows}, key=_protocol_order):
        prow = [r for r in rows if r.protocol == proto]
        out += [f"## {_protocol_heading(prow[0])}", ""]
        body = [[rank, f"[{_esc(r.label)}](#{r.anchor})", r.configuration,
                 *_value_cells(r, columns), _budget(r), _seeds(r),
                 _commit(r), _date(r)] for rank, r in zip(_rank_cells(prow), prow, strict=True)]
        out += _table(_full_header(columns), body)
        if any(r.flagged for r in prow):
            out += ["", _flag_note()]
        out.append("")
    out += ["## Provenance", ""]
    for r in rows:
        out += _provenance(r)
    return "\n".join(out).rstrip() + "\n"


def _n_points(env_id: str, protocol: Mapping) -> str:
    if protocol.get("n_points"):
        return _esc(protocol["n_points"])
    from ..envs.registration import env_spec

    try:
        return f"{env_spec(env_id).task.n_points} (env default)"
    except (ValueError, TypeError, ModuleNotFoundError):
        return "env default"


def _provenance(row: Row) -> list[str]:
    first = row.records[0]
    p = first["protocol"]
    out = [f'<a id="{row.anchor}"></a>', "",
           f"### {_esc(row.label)} ({_esc(row.protocol)} protocol)", "",
           f"- configuration: {row.configuration}",
           f"- protocol: {_esc(p['name'])}, R = {int(p['n_realisations'])}, "
           f"P = {int(p['n_periods'])} (first {int(p.get('n_transient', 1))} dropped), "
           f"seed {int(p['seed'])}, outer samples per period {_n_points(row.env_id, p)}, "
           f"scoring band ({p['band'][0]:g}, {p['band'][1]:g}] Hz"]
    if row.flags:
        out.append(f"- not ranked: {', '.join(row.flags)}")
    for fname, r in zip(row.files, row.records, strict=True):
        prov = r["provenance"]
        seed = _training_seed(r)
        head = f"- record [{_code(fname)}](results/{urllib.parse.quote(fname)})"
        if seed is not None:
            head += f" (training seed {_esc(seed)})"
        out.append(head)
        if r.get("kind") == "robustness":
            per = ", ".join(
                f"{_esc(pl.get('name'))} "
                f"{_num((pl.get('scoring') or {}).get('d_tot'), None, '.1f')}"
                for pl in r.get("plants") or [])
            out.append(f"  - D_tot per plant [dBc]: {per}; worst: "
                       f"{_esc((r.get('summary') or {}).get('worst_plant'))}")
        m = r.get("metrics") or {}
        if m.get("terminated"):
            out.append(f"  - unsafe: left the safe range at agent sample "
                       f"{_esc(m.get('terminated_at_step'))}")
        cmd = get_field(r, "reproduce.command", None)
        if cmd:
            out.append(f"  - reproduce: {_code(cmd)}")
        out.append(f"  - produced by: {_code(' '.join(map(str, prov.get('command') or [])))}")
        commit = _esc(prov.get("git_commit") or "unknown")
        dirty = " (uncommitted changes)" if prov.get("git_dirty") else ""
        out.append(f"  - commit {commit}{dirty}, {_esc(prov.get('date'))}")
        versions = ", ".join(f"{_esc(k)} {_esc(v)}"
                             for k, v in sorted((prov.get("versions") or {}).items()))
        out.append(f"  - versions: {versions}; python {_esc(prov.get('python', '?'))}")
        mach = prov.get("machine") or {}
        out.append(f"  - machine: {_esc(mach.get('platform', '?'))}, "
                   f"{_esc(mach.get('cpu_count', '?'))} CPUs; evaluation wall time "
                   f"{_num(r.get('wall_seconds'), None, '.1f')} s")
        model = r["agent"].get("model")
        if model:
            sha = r["agent"].get("model_sha256")
            out.append(f"  - model {_code(model)}" + (f" (sha256 {_esc(str(sha)[:12])}…)"
                                                      if sha else ""))
        tr = r.get("training") or {}
        if tr:
            tr_items = ", ".join(f"{_esc(k)} {_esc(tr[k])}" for k in sorted(tr) if k != "seed")
            out.append(f"  - training: {tr_items}")
    out.append("")
    return out


def _overview(rows: list[Row]) -> str:
    envs = sorted({r.env_id for r in rows}, key=_env_order)
    out = ["# fblin_gym leaderboards", "",
           "_Generated by `fblin-gym leaderboard` from the result records in "
           "[`results/`](results/); do not edit by hand._", "",
           "Agents are scored by the nonlinear distortion that remains in the closed loop "
           "(nonparametric distortion analysis with odd random-phase multisines; every figure "
           "is defined in [docs/protocol.md](../docs/protocol.md)) over the scoring band, "
           "and ranked by D_tot (lower is better).", "",
           "**Ranking rules.** An entry is flagged " + _FLAG + " and not ranked (it is "
           "listed after the ranked entries) if any of these holds:", ""]
    out += [f"{i}. {rule}" for i, rule in enumerate(RANKING_RULES, 1)] + [""]
    columns = view("overview")
    for env_id in envs:
        erows = [r for r in rows if r.env_id == env_id]
        proto = min({r.protocol for r in erows}, key=_protocol_order)
        prow = [r for r in erows if r.protocol == proto]
        page = page_name(env_id)
        out += [f"## {_esc(env_id)}", "",
                f"Top entries, {_protocol_heading(prow[0])}. Full table, all protocols and "
                f"provenance: [{_esc(page)}]({page}).", ""]
        body = [[rank, f"[{_esc(r.label)}]({page}#{r.anchor})", r.configuration,
                 *_value_cells(r, columns), _seeds(r)]
                for rank, r in list(zip(_rank_cells(prow), prow, strict=True))[:_N_TOP]]
        out += _table(["rank", "agent", "configuration", *[m.header for m in columns],
                       "seeds"], body)
        if any(r.flagged for r in prow[:_N_TOP]):
            out += ["", _flag_note()]
        out.append("")
    out += _COLUMNS_DOC + _PRODUCED_DOC + _submission_doc()
    return "\n".join(out).rstrip() + "\n"


_COLUMNS_DOC = [
    "## Columns", "",
    "- **D_tot / D_odd / D_even** [dBc]: mean output power at all / odd / even detection "
    "lines relative to the mean power at the excited lines, over the scoring band "
    "(power mean over lines).",
    "- **suppression** [dB]: D_tot of open loop on the same seeds minus the agent's D_tot "
    "(power mean: dominated by the strongest, resonant lines of the open loop).",
    "- **suppression, line-dB mean** [dB]: the same with every level in dB averaged over "
    "the lines (how one reads a spectrum plot such as the thesis' figures).",
    "- **dist./noise** [dB]: detection-line power over the noise estimate at those lines "
    "(≈ 0 dB: the remaining distortion is buried in noise).",
    "- **lin. tracking error** [%]: std(y_true − y_ref) / std(y_ref) after the transient "
    "period, y_ref the target linear dynamics driven by the outer input.",
    "- **lin.-dyn. deviation** [dB]: largest |20 log10 |Ĝ/G_target|| over the excited lines "
    "of the scoring band (Ĝ the closed-loop FRF).",
    "- **effort**: RMS(u) / RMS(v), plant input over outer input.",
    "- **clipped** [%]: share of agent samples whose input was clipped at the action "
    "bound (a high effort with clipping means the law chatters at the bound; the sampled "
    "output can still look linear).",
    "- **µs/step**: agent wall time per plant step (machine in the provenance).",
    "- **training budget**, **seeds**: environment steps and training seeds of learned "
    "agents; RL rows show mean ± sample std (ddof = 1) over the seeds.",
    "- **commit**, **date**: code version and time of the evaluation (`+dirty`: "
    "uncommitted changes).", ""]

_PRODUCED_DOC = [
    "## How the records are produced", "",
    "[`entries.json`](entries.json) lists the leaderboard entries (environment, agent, "
    "configuration, model, environment overrides, label); `fblin-gym leaderboard --rerun` "
    "evaluates each with the thesis protocol (`fblin_gym.benchmark.protocol.evaluate`), "
    "writing `results/<env>__<label>.json` atomically, then renders these pages:",
    "", "```sh", "fblin-gym leaderboard --rerun        # all entries, then the pages",
    "fblin-gym leaderboard --rerun --only mpc-ukf", "fblin-gym leaderboard                "
    "# the pages only", "```", "",
    "(`--quick` writes `<env>__<label>__quick.json` with the quick protocol instead, shown "
    "in separate tables.) Entries whose agent is not registered or whose model file is "
    "missing are skipped with a note. Each record also stores a `quick_check`: the "
    "quick-protocol result of the same agent and seed, which the test suite re-evaluates "
    "to check that committed records are reproduced.", ""]


def _submission_doc() -> list[str]:
    by_parent: dict[str, list[str]] = {}
    for p in _required_fields():
        parent, _, leaf = p.rpartition(".")
        by_parent.setdefault(parent, []).append(leaf)
    fields = "\n".join(f"- `{parent}`: " + ", ".join(f"`{x}`" for x in leaves) if parent
                       else "- top level: " + ", ".join(f"`{x}`" for x in leaves)
                       for parent, leaves in by_parent.items())
    return [
        "## How to submit your agent", "",
        "1. **Agent interface.** Implement stable-baselines3's `predict` protocol on a batch "
        "of sub-environments:", "",
        "   ```python",
        "   actions, state = agent.predict(obs, state=None, episode_start=None,",
        "                                  deterministic=True)",
        "   # obs: (n_envs, obs_dim) → actions: (n_envs, 1) plant input u",
        "   ```", "",
        "   Reset internal state (observers) for the rows flagged in `episode_start`. "
        "Optionally expose `config` (a dict, stored in the record; learned agents: "
        "`total_timesteps`, `seed`) and `record()` (per-step values to log). The "
        "observation layout is `env.unwrapped.task_spec.observation_layout` "
        "(`fblin_gym/envs/core.py`).",
        "2. **Register** a factory `make(spec, n_envs, model=None, **config)` with "
        "`fblin_gym.agents.register_agent`, or from your own package through the "
        "`fblin_gym.agents` entry-point group (`fblin-gym list` shows the registered "
        "agents).",
        "3. **Evaluate** with the thesis protocol:", "",
        "   ```sh",
        "   fblin-gym evaluate fblin_gym/Duffing-v0 --agent NAME [--model FILE] "
        "[--config KEY=VALUE ...]",
        "   ```", "",
        "4. **Add an entry** to [`entries.json`](entries.json), run `fblin-gym leaderboard "
        "--rerun --only LABEL`, and open a pull request with the record in "
        "`leaderboards/results/` and the re-rendered pages (the tests check both).", "",
        "**What a record must contain** (JSON, format `fblin_gym.result` version "
        f"{RESULT_FORMAT['version']}, written by `evaluate`; `--rerun` adds `agent.label`, "
        "`agent.group`, `training`, `reproduce` and `quick_check`):", "", fields, ""]


def render(records: Mapping[str, Mapping]) -> dict[str, str]:
    """Render the leaderboard pages from result records.

    Parameters
    ----------
    records : dict
        File name → validated result record (:func:`load_records`).

    Returns
    -------
    dict
        Page file name (relative to the leaderboard folder) → Markdown text:
        ``README.md`` and one :func:`page_name` page per environment.

    Raises
    ------
    ValueError
        If there is no record, or records that share a group disagree on agent or
        configuration.
    """
    if not records:
        raise ValueError("no result records to render (fblin-gym leaderboard --rerun first)")
    for fname, rec in records.items():
        validate_record(rec, fname)
    rows = group_rows(records)
    pages = {"README.md": _overview(rows)}
    for env_id in sorted({r.env_id for r in rows}, key=_env_order):
        pages[page_name(env_id)] = _env_page(env_id, [r for r in rows if r.env_id == env_id])
    return pages


RL_DOC = "../docs/rl.md#results"
"""Link, relative to the pages, to the RL results, budgets and missed targets."""
CURVES_DIR = "curves"
"""Folder beside the pages holding the RL learning curves (``fblin_gym.viz.curves``)."""


def curve_link(page: str, name: str, out_dir) -> str:
    """``page`` with a link to ``curves/<page stem>.png`` under its tables, if that exists.

    The learning curves (validation D_tot and tracking error against training steps) are
    written by ``python -m fblin_gym.viz.curves``; a page without them is unchanged.
    """
    stem = Path(name).stem
    png = Path(out_dir) / CURVES_DIR / f"{stem}.png"
    if name == "README.md" or not png.is_file():
        return page
    csv_ = png.with_suffix(".csv")
    data = f" (data: [`{CURVES_DIR}/{stem}.csv`]({CURVES_DIR}/{stem}.csv))" \
        if csv_.is_file() else ""
    block = (f"Learning curves of the RL runs on this environment (validation D_tot and "
             f"linear tracking error against training steps, per algorithm and seed; the "
             f"legend gives each group's budget and wall time): "
             f"[`{CURVES_DIR}/{stem}.png`]({CURVES_DIR}/{stem}.png){data}. They include "
             f"committed runs that are not entries here (a residual run whose best validated "
             f"policy was its own base law). The budgets tried, the targets missed and each "
             f"learned entry against its base law are in [docs/rl.md]({RL_DOC}).\n\n")
    marker = "## Provenance"
    return page.replace(marker, block + marker, 1) if marker in page else page + "\n" + block


def write_pages(pages: Mapping[str, str], out_dir) -> list[Path]:
    """Write rendered pages into ``out_dir`` (each atomically); returns the paths.

    An environment page links its learning curves (:func:`curve_link`) when
    ``out_dir/curves/<page stem>.png`` exists.
    """
    out_dir = Path(out_dir)
    paths = []
    for name in sorted(pages):
        if Path(name).name != name or name.startswith("."):
            raise ValueError(f"page name {name!r} must be a plain file name")
        path = out_dir / name
        with atomic_output(path, "w") as fh:
            fh.write(curve_link(pages[name], name, out_dir))
        paths.append(path)
    return paths
