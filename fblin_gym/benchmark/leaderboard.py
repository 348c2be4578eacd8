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
* Rows are ranked by the mean linearisation score of the scoring band
  (:mod:`~fblin_gym.benchmark.score`; higher is better, the same order as the mean ``D_tot``
  on the same seeds).  Rows whose scores differ by less than their combined uncertainty
  ``√(u₁² + u₂²)`` share a rank (:func:`shared_ranks`).  A row is flagged, and listed
  unranked after every row that is not, when (:data:`RANKING_RULES`), judged on its mean
  over the training seeds (the worst seed is shown beside it)

  - its (mean) linear-dynamics deviation exceeds :data:`LINEAR_DYNAMICS_TOLERANCE_DB`: it
    does not preserve the target dynamics (an agent could lower ``D_tot`` merely by
    suppressing the output);
  - it clips more than :data:`MAX_CLIPPED_PCT` % of its samples at the action bound, or its
    effort ratio RMS(u)/RMS(v) exceeds :data:`MAX_EFFORT_RATIO`: chattering at the bound is
    not linearisation, however linear the sampled output looks;
  - an episode left the safe range (``metrics.terminated``): the figures cover only the
    samples before it;
  - a learned agent's run-time observer uses a plant model its base law lacks (a
    privileged observer, :func:`.conditions.privileged_observer`, any seed).
* Every row states its conditions in words (:func:`.conditions.conditions_text`), and the
  agent time per plant step in two columns, by timing method.
* Records are validated strictly against the record schema
  (:func:`~fblin_gym.benchmark.record_schema.validate`: types, finite numbers, ranges) and
  their figures checked against the raw figures they derive from before anything is
  rendered; the flags are computed from those figures, never read from a field.
* Every value taken from a record is escaped for Markdown and HTML before it is put on a
  page.  A registered ``fblin_gym/…`` task's page is named after the task
  (``Duffing-v0.md``); any other id gets a slug of the whole id with a hash of it
  (``task-other_Beam-v0-1a2b3c4d5e.md``, :func:`page_name`), so no record can name the
  overview, the suite or the studies page, or another task's page.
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

import hashlib
import json
import math
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from .._atomic import atomic_output
from ..analysis.distortion import power_db
from ..envs.registration import env_name, registered_ids
from . import conditions, record_schema
from .metrics import get_metric, view
from .results import RESULT_FORMAT, read_json
from .score import check_stored, record_scores

__all__ = [
    "LINEAR_DYNAMICS_TOLERANCE_DB",
    "MAX_CLIPPED_PCT",
    "MAX_EFFORT_RATIO",
    "QUICK_CHECK_FIELDS",
    "RANKING_RULES",
    "REQUIRED_FIELDS",
    "RESERVED_PAGES",
    "SUITE_PAGE",
    "SUITE_PROFILE",
    "Row",
    "compare_quick_check",
    "get_field",
    "group_rows",
    "load_records",
    "page_name",
    "quick_check_values",
    "render",
    "score_reference",
    "shared_ranks",
    "suite_profiles",
    "suite_scores",
    "suite_tasks",
    "validate_record",
    "write_pages",
]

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
    conditions.PRIVILEGED_RULE,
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
_SCORE = get_metric("score").path
_SCORE_STD = get_metric("score_std").path
_US = get_metric("agent_us_per_step").path
_TIMING = (conditions.PREDICT, conditions.COMPILED)
_SCORE_U = "score_uncertainty"  # Row.stats key: the uncertainty of the row's mean score
_WORST_SEED = "worst seed"
_N_TOP = 5
_PROTOCOL_ORDER = ("thesis", "quick")
_FLAG = "⚠"
_MISSING = object()


RESERVED_PAGES = ("README.md", "suite.md", "studies.md")
"""Pages of the leaderboard folder that no task's page may be named (case ignored)."""
_OTHER_PREFIX = "task-"
_NAMESPACE = "fblin_gym"  # the package's own tasks keep their names


def _namespace(env_id: str) -> str | None:
    import gymnasium as gym

    return gym.registry[env_id].namespace


def _plain_name(text: str) -> str:
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_.") else "_" for c in text)


def page_name(env_id: str) -> str:
    """Page file name of a task id: letters, digits, ``.``, ``-``, ``_`` only.

    A registered ``fblin_gym/`` task: its name (``fblin_gym/Duffing-v0`` → ``Duffing-v0.md``).
    Any other id (another namespace, a module prefix, an unregistered name): ``task-``, the
    sanitised whole id (shortened) and 10 hex digits of its SHA-256, so that two ids never
    share a page and no id names a registered task's page or one of :data:`RESERVED_PAGES`.
    """
    env_id = str(env_id)
    name = env_name(env_id)
    reserved = {p.casefold() for p in RESERVED_PAGES}
    if (env_id in registered_ids() and _namespace(env_id) == _NAMESPACE
            and _plain_name(name) == name and not name.startswith((".", _OTHER_PREFIX))
            and f"{name}.md".casefold() not in reserved and len(name) <= 100):
        return f"{name}.md"
    digest = hashlib.sha256(env_id.encode("utf-8", "surrogatepass")).hexdigest()[:10]
    stem = _plain_name(env_id.replace("/", "_").replace(":", "_")).strip("._") or "env"
    return f"{_OTHER_PREFIX}{stem[:80]}-{digest}.md"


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

    Also if it stores a linearisation score that differs from its recomputation from the
    raw figures (:func:`~fblin_gym.benchmark.score.check_stored`).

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
    record_schema.validate(record, where)  # types, finite numbers, ranges, nesting
    _check_consistent(record, where)
    check_stored(record, where)  # a stored score must be its recomputation (never read)


_RATIOS = (("d_tot", "p_det", "p_exc"), ("d_odd", "p_odd", "p_exc"),
           ("d_even", "p_even", "p_exc"))


def _check_consistent(record: Mapping, where: str) -> None:
    """Refuse figures that disagree with the raw figures they are computed from.

    ``D_tot``, ``D_odd``, ``D_even`` of every band block (and its open loop) against the
    powers of the block, where stored; ``metrics.terminated`` against the step and rows of
    the end; ``summary_periods`` against the protocol; the scoring band against the
    protocol's band.
    """
    summary = record.get("summary") or {}
    blocks = [(f"summary.{b}", blk) for b, blk in summary.items() if isinstance(blk, Mapping)]
    blocks += [(f"{p}.open_loop", blk["open_loop"]) for p, blk in list(blocks)
               if isinstance(blk.get("open_loop"), Mapping)]
    for path, blk in blocks:
        for d, num, den in _RATIOS:
            if all(blk.get(k) is not None for k in (d, num, den)):
                want = power_db(blk[num]) - power_db(blk[den])
                if not math.isclose(blk[d], want, rel_tol=1e-9, abs_tol=1e-9):
                    raise ValueError(f"{where}: {path}.{d} = {blk[d]!r} differs from "
                                     f"10 log10({num}/{den}) = {want!r} of the same block")
    scoring = summary.get("scoring")
    if isinstance(scoring, Mapping) and list(scoring["band"]) != list(
            record["protocol"]["band"]):
        raise ValueError(f"{where}: summary.scoring.band {scoring['band']!r} differs from "
                         f"protocol.band {record['protocol']['band']!r}")
    m = record["metrics"]
    ended = m.get("terminated_at_step") is not None or bool(m.get("terminated_rows"))
    if bool(m["terminated"]) != ended:
        raise ValueError(f"{where}: metrics.terminated is {m['terminated']!r} but "
                         f"metrics.terminated_at_step is {m.get('terminated_at_step')!r} and "
                         f"metrics.terminated_rows {_short(m.get('terminated_rows'))}")
    sp = record.get("summary_periods")
    if sp is not None and sp > record["protocol"]["n_periods"]:
        raise ValueError(f"{where}: summary_periods = {sp} exceeds protocol.n_periods = "
                         f"{record['protocol']['n_periods']}")


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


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
_FLAG_PRIVILEGED = conditions.PRIVILEGED_OBSERVER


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
        ``"unsafe"``, ``"privileged observer"``; empty for a ranked row.
    records : tuple of dict
    per_seed : tuple
        Per record ``(training seed, score, flags)`` (the flags the record alone would
        get), in the order of :attr:`records`.
    conditions : str
        The entry's conditions in words (plain text:
        :func:`~fblin_gym.benchmark.conditions.conditions_text`).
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
    per_seed: tuple = ()
    conditions: str = ""

    @property
    def flagged(self) -> bool:
        """Whether the row breaks a ranking rule (and is listed unranked)."""
        return bool(self.flags)

    @property
    def anchor(self) -> str:
        """HTML anchor of the row's provenance section."""
        return _slug(f"{self.label}-{self.protocol}")

    def sort_key(self):
        """Flagged rows last, then highest mean score (none: after), mean D_tot, label."""
        s, d = self.stats[_SCORE][0], self.stats[_DTOT][0]
        return (self.flagged, math.inf if s is None else -s, math.inf if d is None else d,
                self.label)

    @property
    def score(self) -> tuple:
        """``(mean score, its uncertainty)`` (:func:`group_rows`); None where undefined."""
        return self.stats[_SCORE][0], self.stats[_SCORE_U][0]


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


def _privileged(records: tuple) -> tuple:
    """The privileged-observer flag of a row (:func:`.conditions.privileged_observer`)."""
    return ((_FLAG_PRIVILEGED,) if any(conditions.privileged_observer(r) for r in records)
            else ())


def score_reference(records: Mapping[str, Mapping], record: Mapping) -> Mapping | None:
    """The open-loop robustness record a robustness ``record`` is scored against, if any.

    A robustness record that does not hold its plants' open-loop figures is scored against
    the record of the same task and protocol that *is* open loop on the same plants and
    seeds: every plant's ``d_tot`` equals the ``open_loop_d_tot`` of ``record``'s plant of
    the same name (:func:`~fblin_gym.benchmark.score.plant_scores`).  None for any other
    record, or if no such record is among ``records``.
    """
    if record.get("kind") != "robustness":
        return None
    plants = record.get("plants") or []
    if not plants or all("open_loop" in p for p in plants):
        return None
    want = {p.get("name"): p.get("open_loop_d_tot") for p in plants}
    for fname in sorted(records):
        cand = records[fname]
        if (cand.get("kind") != "robustness" or cand.get("env_id") != record.get("env_id")
                or cand["protocol"].get("name") != record["protocol"].get("name")):
            continue
        got = {p.get("name"): (p.get("scoring") or {}).get("d_tot")
               for p in cand.get("plants") or []}
        if set(got) == set(want) and all(
                isinstance(got[k], float) and isinstance(want[k], float)
                and math.isclose(got[k], want[k], rel_tol=1e-12) for k in want):
            return cand
    return None


def _record_values(record: Mapping, reference: Mapping | None, metrics) -> dict:
    """Path → value of ``metrics`` in a record; derived metrics (the score) recomputed."""
    scores = record_scores(record, reference)
    return {m.path: (scores.get(m.key) if m.compute is not None and m.key in scores
                     else m.value(record)) for m in metrics}


def _score_uncertainty(scores: list, stds: list) -> tuple:
    """Uncertainty of a row's mean score (noise of the mean ⊕ standard error over seeds)."""
    n = len(scores)
    if not n or any(v is None for v in (*scores, *stds)):
        return (None, None, n)
    noise2 = math.fsum(u * u for u in stds) / n ** 2
    seed2 = 0.0
    if n > 1:
        seed2 = _mean_std(scores)[1] ** 2 / n
    return (math.sqrt(noise2 + seed2), None, n)


def shared_ranks(rows: list[Row]) -> list[str]:
    """Rank cells of rows in ranking order: shared ranks within uncertainty.

    Flagged rows get ``—``.  A ranked row whose score lies within the combined uncertainty
    ``√(u₁² + u₂²)`` of the first row of the current rank (the row that opened it) shares
    that rank, shown as ``=k``; otherwise it opens a new rank, its position among the
    ranked rows (``1, =1, 3``).  A row without a score or uncertainty opens its own rank.
    """
    out, n, lead, lead_rank = [], 0, None, None
    for r in rows:
        if r.flagged:
            out.append("—")
            continue
        n += 1
        s, u = r.score
        if lead is not None and s is not None and u is not None \
                and abs(lead[0] - s) < math.hypot(lead[1], u):
            out.append(f"={lead_rank}")
            continue
        lead, lead_rank = ((s, u) if s is not None and u is not None else None), n
        out.append(str(n))
    if any(c.startswith("=") for c in out):
        first = {c[1:] for c in out if c.startswith("=")}
        out = [f"={c}" if c in first else c for c in out]
    return out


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
        shown = (*view("leaderboard"), *view("overview"), get_metric("score"),
                 get_metric("score_std"))
        values = [_record_values(r, score_reference(records, r), shown) for r in recs]
        stats = {m.path: _mean_std([v[m.path] for v in values]) for m in shown}
        stats[_SCORE_U] = _score_uncertainty([v[_SCORE] for v in values],
                                             [v[_SCORE_STD] for v in values])
        stats[_TERMINATED] = (None, None, 0)
        per_seed = tuple(
            (_training_seed(r), v[_SCORE],
             _flags({k: (v.get(k), None, 1) for k in (_LDD, _CLIPPED, _EFFORT)}, (r,)))
            for r, v in zip(recs, values, strict=True))
        rows.append(Row(env_id=env_id, protocol=proto,
                        label=name if kind == "group" else _label(first, name),
                        agent=_agent_name(first), configuration=_format_config(recs),
                        files=tuple(m[0] for m in members), stats=stats,
                        flags=_flags(stats, recs) + _privileged(recs), records=recs,
                        per_seed=per_seed,
                        conditions=conditions.conditions_text(records, recs)))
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
    return shared_ranks(rows)


def _worst_seed(row: Row) -> str:
    """The seed of lowest score and the seeds that alone would break a ranking rule."""
    if len(row.per_seed) < 2:
        return "—"
    scored = [p for p in row.per_seed if p[1] is not None]
    text = "n/a"
    if scored:
        seed, s, _ = min(scored, key=lambda p: p[1])
        text = f"{format(s, '.1f')} (seed {_esc(seed)})"
    broken = [f"seed {_esc(p[0])}: {', '.join(p[2])}" for p in row.per_seed if p[2]]
    if broken:
        text += f" {_FLAG} " + "; ".join(broken)
    return text


def _headers(columns) -> list[str]:
    """Headers of the metric ``columns``, the worst-seed column after the score."""
    out = []
    for m in columns:
        if m.path == _US:
            out += [conditions.TIMING_HEADERS[k] for k in _TIMING]
            continue
        out.append(m.header)
        if m.path == _SCORE:
            out.append(_WORST_SEED)
    return out


def _value_cells(row: Row, columns) -> list[str]:
    """Cells of the metrics ``columns`` (registry entries) of a row, flags appended."""
    cells = []
    for m in columns:
        path = m.path
        if path == _SCORE:
            mean, u = row.score
            cells += [_num(mean, u, m.fmt), _worst_seed(row)]
            continue
        if path == _US:
            t = conditions.timing(row.records)
            cells += [conditions.timing_text(t[k][0], t[k][1], k, m.fmt) for k in _TIMING]
            continue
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
    numeric = ({m.header for m in (*view("leaderboard"), *view("overview"))} | {_WORST_SEED}
               | set(conditions.TIMING_HEADERS.values()))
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
            f"rule: {rules}. The rules judge an entry on its mean over training seeds; "
            f"{_FLAG} in the worst-seed column marks a seed that alone would break one.")


def _table_notes(rows: list[Row], ranks: list[str]) -> list[str]:
    out = []
    if any(c.startswith("=") for c in ranks):
        out += ["", _SHARED_NOTE]
    if any(r.score[0] is not None and r.score[1] is None for r in rows):
        out += ["", _NO_U_NOTE]
    if any(r.flagged for r in rows) or any(p[2] for r in rows for p in r.per_seed
                                           if len(r.per_seed) > 1):
        out += ["", _flag_note()]
    return out


_SHARED_NOTE = ("= shared rank: the entry's score lies within the combined uncertainty "
                "√(u₁² + u₂²) of the score of the entry that opened the rank (u the ± of the "
                "score column), so the two are not told apart by this evaluation.")
_CONDITIONS_NOTE = (
    "Conditions: for a learned entry its base law (u = u_base + scale·a) and that law's "
    "handicap, the observer that feeds the policy and the plant model its filter runs on, "
    "the seeds that kept their base law (their evaluation equals the base-law record's "
    f"within a relative {conditions.KEPT_BASE_RTOL:g}: no validation beat step 0), the "
    "training budget, what the policy was trained with beyond the environment's reward and a "
    "feed-forward policy (trained with: a reward relative to the base law, action penalties, "
    "a recurrent policy), and the information used in training only (" + conditions.TRAINING_ONLY
    + "); for any other entry the agent and its handicap. " + _FLAG + " "
    + conditions.PRIVILEGED_OBSERVER + ": the observer uses a plant model the base law lacks; "
    "the entry is listed, not ranked.")
_TIMING_NOTE = (
    "Timing: \"" + conditions.TIMING_HEADERS[conditions.PREDICT] + "\" is the wall time of "
    "the agent's predict calls per plant step; \"" + conditions.TIMING_HEADERS[conditions.COMPILED]
    + "\" is, for an agent compiled into the environment's loop, the closed-loop rollout's "
    "time minus the open-loop rollout's, per plant step (\"below resolution\": the difference "
    "was at most 0). The two methods are not comparable. n/a: the record holds no figure of "
    "that method (robustness records written before the method was recorded do not name "
    "it).")
_NO_U_NOTE = ("A score without ± comes from a robustness record that does not store its "
              "line counts: its uncertainty is not known, and it shares no rank.")


def _full_header(columns) -> list[str]:
    return ["rank", "agent", "configuration", "conditions", *_headers(columns),
            "training budget", "seeds", "commit", "date"]


def _conditions_cell(row: Row) -> str:
    """The row's conditions in words, escaped; ⚠ first for a privileged observer."""
    text = _esc(row.conditions)
    return f"{_FLAG} {text}" if _FLAG_PRIVILEGED in row.flags else text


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
        body = [[rank, f"[{_esc(r.label)}](#{r.anchor})", r.configuration, _conditions_cell(r),
                 *_value_cells(r, columns), _budget(r), _seeds(r),
                 _commit(r), _date(r)] for rank, r in zip(_rank_cells(prow), prow, strict=True)]
        out += _table(_full_header(columns), body)
        out += _table_notes(prow, _rank_cells(prow))
        out += ["", _CONDITIONS_NOTE, "", _TIMING_NOTE]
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
           f"- conditions: {_esc(row.conditions)}",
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
           "and ranked by the linearisation score: 0 is open loop, 100 the sensor's noise "
           "floor, both measured on the same seeds (higher is better; on one task the "
           "same order as D_tot). Entries whose scores differ by less than their combined "
           "uncertainty share a rank (=). Every agent's scores over all tasks: "
           "[suite.md](suite.md).", "",
           "**Ranking rules.** An entry is flagged " + _FLAG + " and not ranked (it is "
           "listed after the ranked entries) if any of these holds, judged on its mean over "
           "training seeds (the worst-seed column shows the seed of lowest score, and "
           + _FLAG + " there a seed that alone breaks a rule):", ""]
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
                 _conditions_cell(r), *_value_cells(r, columns), _seeds(r)]
                for rank, r in list(zip(_rank_cells(prow), prow, strict=True))[:_N_TOP]]
        out += _table(["rank", "agent", "configuration", "conditions", *_headers(columns),
                       "seeds"], body)
        out += _table_notes(prow[:_N_TOP], _rank_cells(prow)[:_N_TOP])
        out.append("")
    out += _COLUMNS_DOC + _PRODUCED_DOC + _submission_doc()
    return "\n".join(out).rstrip() + "\n"


_COLUMNS_DOC = [
    "## Columns", "",
    "- **score**: 100 · (D_tot of open loop − D_tot) / (D_tot of open loop − D_floor), "
    "D_floor the open loop's noise estimate at the detection lines relative to its "
    "excited-line output, on the same seeds: 0 is open loop, 100 the noise floor (above "
    "100: the agent's distortion-plus-noise lies below the open loop's floor, e.g. a higher "
    "excited-line output). ± is the standard uncertainty of the (mean) score: the noise of "
    "the evaluation, combined for RL rows with the standard error over seeds. Robustness "
    "pages: the worst plant's score. Defined in "
    "[docs/protocol.md](../docs/protocol.md#linearisation-score).",
    "- **worst seed**: the lowest score among an RL row's training seeds, and any seed "
    "that alone would break a ranking rule (" + _FLAG + ").",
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
    "- **conditions**: the entry in words: base law and handicap, observer (⚠ "
    + conditions.PRIVILEGED_OBSERVER + ": it uses a plant model the base law lacks, and the "
    "entry is not ranked), seeds that kept their base law, training budget, and what was "
    "used in training only (" + conditions.TRAINING_ONLY + ").",
    "- **µs/step, predict calls** / **µs/step, compiled loop (rollout difference)**: agent "
    "wall time per plant step, by how it was measured (machine in the provenance): the "
    "agent's predict calls, or the closed-loop minus the open-loop rollout for an agent "
    "compiled into the environment's loop (\"below resolution\" where that difference "
    "was at most 0). The two are not comparable.",
    "- **training budget**, **seeds**: environment steps and training seeds of learned "
    "agents; RL rows show mean ± sample std (ddof = 1) over the seeds.",
    "- **commit**, **date**: code version and time of the evaluation (`+dirty`: "
    "uncommitted changes).", ""]

_PRODUCED_DOC = [
    "## How the records are produced", "",
    "[`entries.json`](entries.json) lists the leaderboard entries (environment, agent, "
    "configuration, model, environment overrides, label); `fblin-gym leaderboard --rerun` "
    "evaluates each with the thesis protocol (`fblin_gym.benchmark.protocol.evaluate`), "
    "writing `runs/leaderboard/results/<env>__<label>.json` atomically, renders the pages "
    "from them in `runs/leaderboard/`, and compares each record with the committed one in "
    "`results/` (exit status 1 if a figure differs). `--update` writes the records into "
    "`results/` and the pages here instead, replacing the committed ones:",
    "", "```sh", "fblin-gym leaderboard --rerun --only mpc-ukf      # check against results/",
    "fblin-gym leaderboard --rerun --only mpc-ukf --update   # replace the committed records",
    "fblin-gym leaderboard --rerun --update                  # all entries, then the pages",
    "fblin-gym leaderboard                                   # the pages only", "```", "",
    "(`--quick` writes `<env>__<label>__quick.json` with the quick protocol instead, "
    "compared with the committed record's quick check, and shown in separate tables.) "
    "Entries whose agent is not registered or whose model file is missing are skipped with "
    "a note. Each record also stores a `quick_check`: the quick-protocol result of the same "
    "agent and seed, which the test suite re-evaluates to check that committed records are "
    "reproduced.", ""]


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
        "--rerun --only LABEL --update`, and open a pull request with the record in "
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
    taken = {p.casefold(): "" for p in RESERVED_PAGES}
    for env_id in sorted({r.env_id for r in rows}, key=_env_order):
        name = page_name(env_id)
        if name.casefold() in taken:  # (page_name makes this impossible; never overwrite)
            raise ValueError(f"the page {name} of {env_id!r} is already the page of "
                             f"{taken[name.casefold()] or 'the leaderboard itself'!r}")
        taken[name.casefold()] = env_id
        pages[name] = _env_page(env_id, [r for r in rows if r.env_id == env_id])
    pages[SUITE_PAGE] = _suite_page(rows)
    return pages


# -- the suite page ---------------------------------------------------------------------

SUITE_PAGE = "suite.md"
"""The page of every agent's scores over every task (:func:`render`)."""
SUITE_PROFILE = "suite_profile.png"
"""The performance-profile figure beside it (``fblin_gym.viz.profile``)."""
PROFILE_TAU = tuple(float(t) for t in range(-25, 126))
"""Score thresholds τ of the performance profiles."""


def _track(env_id: str) -> str:
    from ..envs.registration import env_spec
    from ..envs.spec import TRACKS

    try:
        return env_spec(env_id).track
    except (ValueError, TypeError, KeyError, ModuleNotFoundError):
        return TRACKS[0]


def suite_tasks(rows: list[Row]) -> list[tuple[str, str]]:
    """``(track, env_id)`` of every task of ``rows``, ordered by track then environment."""
    from ..envs.spec import TRACKS

    def order(env_id):
        t = _track(env_id)
        return (TRACKS.index(t) if t in TRACKS else len(TRACKS), _env_order(env_id))

    return [(_track(e), e) for e in sorted({r.env_id for r in rows}, key=order)]


def _suite_rows(rows: list[Row]) -> dict[str, dict[str, Row]]:
    """Label → env id → the row of that label on the env's main protocol."""
    out: dict[str, dict[str, Row]] = {}
    for env_id in sorted({r.env_id for r in rows}, key=_env_order):
        erows = [r for r in rows if r.env_id == env_id]
        proto = min({r.protocol for r in erows}, key=_protocol_order)
        for r in erows:
            if r.protocol == proto:
                out.setdefault(r.label, {})[env_id] = r
    return out


def suite_scores(rows: list[Row]) -> dict[str, dict[str, list[float]]]:
    """Label → env id → the scores of its runs (seeds); tasks without a score left out."""
    out: dict[str, dict[str, list[float]]] = {}
    for label, per_env in _suite_rows(rows).items():
        for env_id, r in per_env.items():
            vals = [p[1] for p in r.per_seed]
            if vals and all(v is not None for v in vals):
                out.setdefault(label, {})[env_id] = vals
    return out


def _track_tasks(tasks) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for track, env_id in tasks:
        out.setdefault(track, []).append(env_id)
    return out


def _track_title(track: str, envs) -> str:
    return f"{track} track ({', '.join(env_name(e) for e in envs)})"


def _profiled(per_task: Mapping, envs) -> bool:
    """Whether an agent's runs enter a track's profile: every task, equal run counts."""
    return all(e in per_task for e in envs) and len({len(per_task[e]) for e in envs}) == 1


def suite_profiles(rows: list[Row]) -> list[dict]:
    """Per track, the performance profiles of the agents evaluated on every task of it.

    Returns
    -------
    list of dict
        ``{"title", "track", "tasks", "tau", "profiles", "cis"}`` per track with at least one
        such agent (:func:`fblin_gym.benchmark.suite.performance_profiles`).
    """
    from .suite import performance_profiles

    scores = suite_scores(rows)
    out = []
    for track, envs in _track_tasks(suite_tasks(rows)).items():
        prof, cis = performance_profiles(
            {a: per for a, per in scores.items() if _profiled(per, envs)}, envs, PROFILE_TAU)
        if prof:
            out.append({"title": _track_title(track, envs),
                        "track": track, "tasks": envs, "tau": list(PROFILE_TAU),
                        "profiles": prof, "cis": cis})
    return out


def _interval(a) -> str:
    if a.low == a.high:
        return format(a.point, ".1f")
    return f"{a.point:.1f} [{a.low:.1f}, {a.high:.1f}]"


def _suite_page(rows: list[Row]) -> str:
    from .suite import BOOTSTRAP_REPS, BOOTSTRAP_SEED, aggregate

    tasks = suite_tasks(rows)
    per_label = _suite_rows(rows)
    scores = suite_scores(rows)
    aggs = {label: aggregate(per_task) for label, per_task in scores.items() if per_task}
    tracks = ", ".join(f"**{t}**: " + ", ".join(_esc(env_name(e)) for tt, e in tasks if tt == t)
                       for t in dict.fromkeys(t for t, _ in tasks))
    out = ["# fblin_gym suite — every agent on every task", "",
           "_Generated by `fblin-gym leaderboard` from the result records in "
           "[`results/`](results/); do not edit by hand._", "",
           "The [linearisation score](../docs/protocol.md#linearisation-score) of every "
           "leaderboard entry (rows: the entry labels of the [leaderboards](README.md)) on "
           "every task (columns, grouped by track: " + tracks + "), mean over training seeds, "
           "on each task's main protocol (robustness tasks: the worst plant). 0 is open loop, "
           "100 the sensor's noise floor. — : not evaluated on that task (never counted as 0); "
           + _FLAG + " : the entry breaks a ranking rule there (it is not ranked on that "
           "task's page; its score still counts here).", "",
           "**Aggregates** (Agarwal et al. 2021, *Deep reinforcement learning at the edge of "
           "the statistical precipice*, with the `rliable` package): the median over the "
           "agent's tasks of its mean score per task, and the interquartile mean (IQM) over "
           "all its runs and tasks, each with a 95 % stratified-bootstrap interval [low, "
           f"high] (runs resampled within each task; {BOOTSTRAP_REPS} resamples, seed "
           f"{BOOTSTRAP_SEED}). An agent is aggregated **only over the tasks it has** "
           "(column *tasks*): aggregates of agents with different task sets are not directly "
           "comparable. An agent with one run per task (a deterministic agent, no training "
           "seeds) has no run-to-run spread: its aggregate is shown without an interval. "
           "Rows are ordered by IQM.", ""]
    header = ["agent", *[f"{_esc(env_name(e))} ({_esc(t)})" for t, e in tasks], "tasks",
              "median", "IQM"]
    lines = ["| " + " | ".join(header) + " |",
             "|---|" + "|".join("---:" for _ in header[1:]) + "|"]

    def order(label):
        a = aggs.get(label)
        return (a is None, -a["iqm"].point if a else 0.0, label)

    for label in sorted(per_label, key=order):
        cells = [_esc(label)]
        for _, env_id in tasks:
            r = per_label[label].get(env_id)
            if r is None:
                cells.append("—")
                continue
            mean = r.stats[_SCORE][0]
            text = "n/a" if mean is None else format(mean, ".1f")
            text = f"[{text}]({page_name(env_id)}#{r.anchor})"
            cells.append(text + (f" {_FLAG}" if r.flagged else ""))
        a = aggs.get(label)
        n = len(scores.get(label, {}))
        cells += [str(n), _interval(a["median"]) if a else "—",
                  _interval(a["iqm"]) if a else "—"]
        lines.append("| " + " | ".join(cells) + " |")
    out += [*lines, ""]
    out += ["## Performance profiles", "",
            f"[`{SUITE_PROFILE}`]({SUITE_PROFILE}): per track, the share of an agent's runs "
            "(seeds × tasks) scoring above τ, against τ, with 95 % stratified-bootstrap bands "
            "(rliable), for the agents evaluated on every task of the track (written by "
            "`fblin-gym leaderboard` with the pages; the dashed line is the noise floor).", ""]
    for track, envs in _track_tasks(tasks).items():
        agents = [a for a, per in scores.items() if _profiled(per, envs)]
        if agents:
            out.append(f"- {_esc(_track_title(track, envs))}: "
                       + ", ".join(_esc(a) for a in agents))
    return "\n".join(out).rstrip() + "\n"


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
