"""Typed definition of the result record (``fblin_gym.result``, version 2).

The models below describe every record ``evaluate``, ``evaluate --robustness``, the
leaderboard (``--rerun``), the studies and ``fblin-gym sweep`` write: evaluation records,
robustness records (``kind: "robustness"``, per-plant blocks under ``plants``), records
with a sine test, and learned agents with their training information.  Blocks whose content
is open (agent configuration, plant keywords, package versions) accept any key; the top
level and the fixed blocks accept the keys listed here and more figures (a new metric needs
no schema change).

Two files are generated from the models and committed:

* :data:`SCHEMA_FILE` (``record.schema.json``, JSON Schema 2020-12, in the package), which
  the tests check every committed record against with ``jsonschema``;
* the record table of ``docs/protocol.md`` (between ``<!-- record-table:start -->`` and
  ``<!-- record-table:end -->``).

``python -m fblin_gym.benchmark.record_schema --update`` rewrites both; ``--check`` exits
with status 1 if either differs from a fresh generation (a test runs the check).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

__all__ = ["DOCS_FILE", "MAX_DEPTH", "SCHEMA_FILE", "Record", "check", "json_schema",
           "load_schema", "record_table", "update", "updated_docs", "validate"]

SCHEMA_FILE = Path(__file__).with_name("record.schema.json")
"""The committed JSON Schema of a result record (package data)."""
DOCS_FILE = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
"""The document holding the generated record table (in a source checkout)."""
_MARK = "record-table"

MAX_DB = 3100.0
"""Largest magnitude of a figure in dB (a float64 power ratio stays within ±3083 dB)."""
MAX_COUNT = 10**6
"""Largest realisation or period count of a protocol."""


def _ordered(band: list[float]) -> list[float]:
    if not 0 <= band[0] < band[1]:
        raise ValueError(f"a band must satisfy 0 <= low < high, got {band!r}")
    return band


Num = float | None
NonNeg = Annotated[float, Field(ge=0)]
NonNegNum = NonNeg | None
Pct = Annotated[float, Field(ge=0, le=100)]
Db = Annotated[float, Field(ge=-MAX_DB, le=MAX_DB)]
DbNum = Db | None
Count = Annotated[int, Field(ge=0)]
CountNum = Count | None
Deviation = Annotated[float, Field(ge=0, le=MAX_DB)]  # a largest |dB| deviation
Seed = Annotated[int, Field(ge=0, le=2**64 - 1)]
Band = Annotated[list[float], Field(min_length=2, max_length=2,
                                    description="(low, high] frequencies [Hz]"),
                 AfterValidator(_ordered)]

_CONFIG = {"allow_inf_nan": False}  # no NaN or infinity anywhere


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow", **_CONFIG)


class Information(_Open):
    """What a learned agent's observer and base law know about the plant at run time."""

    observer_model: str | None = Field(
        None, description="plant model the observer's filter uses (`nominal plant`, "
        "`identified model`, `assumed plant (…)`, `model file NAME`; null: none)")
    base_model: str | None = Field(None, description="plant model the base law uses (the "
                                   "same labels)")


class Agent(_Open):
    """The agent: registry name, model file and configuration."""

    name: str = Field(description="registered agent name")
    config: dict[str, Any] = Field(default_factory=dict, description="agent configuration")
    model: str | None = Field(None, description="model file (repository-relative)")
    model_sha256: str | None = None
    label: str | None = Field(None, description="leaderboard entry label")
    group: str | None = Field(None, description="training seeds sharing a leaderboard row")
    resolved_config: dict[str, Any] | None = Field(
        None, description="the agent's own, complete configuration")
    information: Information | None = Field(
        None, description="learned agents: the plant models the observer and the base law "
        "use at run time (the privileged-observer rule; older records: derived from "
        "`resolved_config`)")


class RobustnessSet(_Open):
    """The fixed set of perturbed plants of a robustness record."""

    base: str
    n_random: Count
    seed: Seed
    corners: list[dict[str, float]]


class Protocol(_Open):
    """The distortion protocol the record was scored with."""

    name: str
    n_realisations: Annotated[int, Field(ge=1, le=MAX_COUNT)]
    n_periods: Annotated[int, Field(ge=1, le=MAX_COUNT)]
    n_transient: Annotated[int, Field(ge=0, le=MAX_COUNT)] = 1
    seed: Seed
    band: Band
    extended_band: Band | None = None
    resonance_band: Band | None = None
    n_points: Annotated[int, Field(ge=4, le=10**8)] | None = None
    rms: Annotated[float, Field(gt=0)] | None = None
    sine_seconds: Annotated[float, Field(gt=0)] | None = None
    sine_transient_seconds: NonNegNum = None
    robustness: RobustnessSet | None = None
    perturbation: dict[str, Band] | None = Field(
        None, description="parameter -> (low, high) factor range of the drawn plants")


class BandFigures(_Open):
    """Distortion figures over a band (every one ``null`` over an empty line set)."""

    n_excited: CountNum = None
    n_odd: CountNum = None
    n_even: CountNum = None
    p_exc: NonNegNum = None
    p_odd: NonNegNum = None
    p_even: NonNegNum = None
    p_det: NonNegNum = None
    p_noise: NonNegNum = None
    p_noise_odd: NonNegNum = None
    p_noise_even: NonNegNum = None
    p_noise_exc: NonNegNum = None
    d_odd: DbNum = None
    d_even: DbNum = None
    d_tot: DbNum = None
    dnr_tot: DbNum = None
    dnr_odd: DbNum = None
    dnr_even: DbNum = None
    output_level_db: DbNum = None
    noise_level_db: DbNum = None
    d_odd_dbmean: DbNum = None
    d_even_dbmean: DbNum = None
    d_tot_dbmean: DbNum = None
    dnr_tot_dbmean: DbNum = None
    dnr_odd_dbmean: DbNum = None
    dnr_even_dbmean: DbNum = None
    suppression_odd: DbNum = None
    suppression_even: DbNum = None
    suppression_tot: DbNum = None
    suppression_odd_dbmean: DbNum = None
    suppression_even_dbmean: DbNum = None
    suppression_tot_dbmean: DbNum = None
    linear_dynamics_deviation_db: Deviation | None = None
    score: Num = Field(None, description="linearisation score (power mean); recomputed from "
                       "the figures when read, never trusted")
    score_std: NonNegNum = Field(None, description="standard uncertainty of `score`")
    score_dbmean: Num = Field(None, description="linearisation score (line-dB mean)")
    score_dbmean_std: NonNegNum = Field(None, description="standard uncertainty of `score_dbmean`")


class BandSummary(BandFigures):
    """A ``summary.<band>`` block: the band, its figures and open loop's."""

    band: Band
    open_loop: BandSummary | None = None


class ScoringBand(BandSummary):
    """``summary.scoring``: the leaderboard's ranking figures are numbers."""

    d_tot: Db
    linear_dynamics_deviation_db: Deviation


class Summary(BaseModel):
    """Distortion summary per band; robustness records add ``mean`` and ``worst_plant``."""

    model_config = ConfigDict(extra="allow", **_CONFIG)
    __pydantic_extra__: dict[str, BandSummary]

    scoring: ScoringBand
    mean: BandFigures | None = Field(None, description="robustness: means over the plants")
    worst_plant: str | None = Field(None, description="robustness: the plant of worst D_tot")


class Table33(_Open):
    """Thesis Table 3.3 figures of an agent with a filtered output."""

    measured_output_rms_m: NonNeg
    mpc_error_rms_m: NonNeg
    mpc_error_pct: NonNeg
    ukf_error_rms_m: NonNeg
    ukf_error_pct: NonNeg


class SignalMetrics(_Open):
    """Signal metrics over the steady periods."""

    linear_tracking_error_pct: NonNegNum
    effort_rms_ratio: NonNegNum
    u_max_abs: NonNeg
    clipped_pct: Pct
    terminated: bool
    terminated_at_step: CountNum = None
    terminated_rows: list[Count] | None = None
    n_clipped: CountNum = None
    output_rms_m: NonNegNum = None
    true_output_rms_m: NonNegNum = None
    samples_scored: CountNum = None


class Metrics(SignalMetrics):
    """The agent's signal metrics and timing."""

    agent_us_per_step: NonNegNum
    agent_seconds: NonNegNum = None
    agent_time: str | None = None
    rollout_seconds: NonNegNum = None
    table_3_3: Table33 | None = None


class SineFigures(_Open):
    """Figures of the sine test."""

    tracking_error_pct: NonNegNum
    u_max_abs: NonNegNum = None
    output_rms_m: NonNegNum = None
    terminated: bool | None = None
    terminated_at_step: CountNum = None
    filtered_tracking_error_pct: NonNegNum = None
    observer_error_pct: NonNegNum = None


class Sine(SineFigures):
    """The sine test of the agent, with open loop's."""

    amplitude: NonNeg
    amplitude_unit: str | None = None
    frequency: Annotated[float, Field(gt=0)]
    seconds: Annotated[float, Field(gt=0)]
    open_loop: SineFigures | None = None


class LineLevels(_Open):
    """Per-line levels of one line set."""

    freq: list[float]
    level_db: list[float]
    noise_db: list[float]


class LineSpectra(_Open):
    """Per-line levels of the excited, odd and even lines."""

    excited: LineLevels
    odd: LineLevels
    even: LineLevels


class Spectra(_Open):
    """Per-line levels for plots, agent and open loop."""

    agent: LineSpectra | None
    open_loop: LineSpectra | None


class PlantMetrics(SignalMetrics):
    """Signal metrics of the agent on one perturbed plant."""

    agent_us_per_step: NonNegNum = None


class Plant(_Open):
    """One plant of a robustness record."""

    name: str
    params: dict[str, float]
    scoring: BandFigures
    open_loop_d_tot: DbNum = None
    open_loop: BandFigures | None = Field(
        None, description="open loop's figures on the plant the score is computed from")
    metrics: PlantMetrics
    sine: SineFigures | None = None


class Machine(_Open):
    """The machine of the run."""

    platform: str
    cpu_count: Annotated[int, Field(ge=1)] | None


class Executor(_Open):
    """Where the run was executed."""

    kind: Literal["local", "ray"]


class Provenance(_Open):
    """What produced the record."""

    command: list[str]
    git_commit: str | None
    git_dirty: bool | None = None
    versions: dict[str, str]
    python: str
    machine: Machine
    date: str
    executor: Executor | None = None
    sweep: dict[str, Any] | None = None


class Training(_Open):
    """Training of a learned agent."""

    algo: str | None = None
    seed: Seed | None = None
    total_timesteps: CountNum = None
    status: str | None = None
    run_config: str | None = None
    train_seconds: NonNegNum = None
    wall_seconds: NonNegNum = None
    privileged: list[str] | None = Field(
        None, description="information used in training only (e.g. the reward from the "
        "noise-free output); older records: the environment's reward")
    objective: dict[str, Any] | None = Field(
        None, description="what the policy was trained with beyond the environment's reward "
        "and a feed-forward policy: `reward` (\"relative-to-base\"), `smooth_penalty`, "
        "`gain_penalty`, `policy` and `lstm_hidden_size` of a recurrent policy; absent: "
        "nothing beyond")


class Reproduce(_Open):
    """How to reproduce the record."""

    command: str


class QuickCheck(_Open):
    """The quick-protocol re-evaluation the tests compare against."""

    protocol: Protocol
    values: dict[str, Num]


class Artefact(_Open):
    """A figure file of the run."""

    file: str
    sha256: str


class Record(BaseModel):
    """A result record (``fblin_gym.result``, version 2)."""

    model_config = ConfigDict(extra="forbid", title="fblin_gym.result", **_CONFIG)

    format: Literal["fblin_gym.result"] = Field(description='`"fblin_gym.result"`')
    version: Literal[2] = Field(description="`2`")
    kind: Literal["robustness"] | None = Field(
        None, description='absent for an evaluation; `"robustness"` for a robustness record '
        "(`plants`, worst cases)")
    env_id: str = Field(description="the task id")
    agent: Agent = Field(description="`name`, `model` (file), `config`; leaderboard records add "
                         "`label`, `group`, `model_sha256`, `resolved_config` (the agent's "
                         "own configuration), and for learned agents `information` (the "
                         "plant models its observer and base law use)")
    protocol: Protocol = Field(
        description="`name`, `n_realisations`, `n_periods`, `n_transient`, `seed`, `band`, "
        "`extended_band`, `resonance_band`, `n_points`, `rms`, `sine_seconds`, "
        "`sine_transient_seconds`; robustness records add `robustness` (`base`, `n_random`, "
        "`seed`, `corners`) and `perturbation` (parameter → factor range)")
    env_overrides: dict[str, Any] = Field(
        description="`gym.make`/`--env` keywords applied (JSON; a whole plant as its "
        "description)")
    reset_options: dict[str, Any] | None = Field(
        None, description="extra reset options of every rollout (e.g. `plant_params` of a "
        "perturbed task), if any")
    summary: Summary | None = Field(
        description="`scoring`, and `extended`/`resonance` where the protocol defines them "
        "(any other name: a band of a study): see below; robustness records: `scoring` holds "
        "the worst case over the plants (the score: the lowest plant score with its own "
        "uncertainty), `mean` the means, `worst_plant` the plant of worst D_tot; every band "
        "block holds the linearisation `score`, `score_std`, `score_dbmean`, "
        "`score_dbmean_std`; `null` if the run ended too early")
    summary_periods: CountNum = Field(
        None, description="periods the distortion summary used (P, or fewer after an early "
        "end)")
    metrics: Metrics = Field(
        description="the [signal metrics](#signal-metrics) of the agent; also "
        "`output_rms_m`, `true_output_rms_m`, `samples_scored`, `agent_seconds`, "
        "`agent_time`, `rollout_seconds` (robustness records: the worst case over the "
        "plants)")
    open_loop_metrics: SignalMetrics | None = Field(
        None, description="the same signal metrics of open loop")
    sine: Sine | None = Field(
        None, description="`amplitude`, `frequency`, `seconds`, `tracking_error_pct`, "
        "`u_max_abs`, `output_rms_m`, `terminated`, `terminated_at_step`, "
        "`filtered_tracking_error_pct`, `observer_error_pct` (filtered agents), `open_loop` "
        "(the same for open loop)")
    spectra: Spectra | None = Field(
        None, description="per-line levels for plots: `agent`, `open_loop` → `excited`, "
        "`odd`, `even` → `freq` [Hz], `level_db`, `noise_db` [dB re 1 m²], up to 1.5 × the "
        "highest band edge")
    plants: list[Plant] | None = Field(
        None, description="robustness records: per plant `name`, `params`, `scoring` (the "
        "band figures, the line counts and the plant's score), `open_loop_d_tot`, "
        "`open_loop` (open loop's figures on the plant), `metrics`, `sine`")
    analysis: dict[str, Any] | None = Field(
        None, description="`fblin-gym analyse` only: the full per-bin analysis (`freqs`, "
        "`level_y`, `noise_y`, `level_u`, `frf`, line sets; several hundred kB)")
    artefacts: dict[str, Artefact] | None = Field(
        None, description="figure files of the run → `file`, `sha256`")
    wall_seconds: NonNeg = Field(description="wall time of the whole evaluation [s]")
    provenance: Provenance = Field(
        description="`command`, `git_commit`, `git_dirty` (a tracked file of the repository "
        "changed; the generated `leaderboards/` and `runs/` do not count), `versions` of the "
        "packages, `python`, `machine` (`platform`, `cpu_count`), `date` (UTC), `executor` "
        "(where it ran: `{\"kind\": \"local\"}`, or `{\"kind\": \"ray\", \"ray\": version, "
        "\"address\", \"node_ip\", \"node_id\"}` for a Ray task), and for a `fblin-gym sweep` "
        "cell `sweep` (`config_hash` of the cell, `cell` index, `grid` values, `sweep_file`, "
        "`reproduce`: the equivalent `fblin-gym evaluate` command)")
    training: Training | None = Field(
        None, description="leaderboard records of learned agents: `algo`, `seed`, "
        "`total_timesteps`, `status`, `run_config`, `train_seconds`, `wall_seconds`, "
        "`privileged` (information used in training only), `objective` (what the policy "
        "was trained with beyond the environment's reward and a feed-forward policy) "
        "(`null` for other agents)")
    reproduce: Reproduce | None = Field(
        None, description="leaderboard records: the `fblin-gym evaluate` `command` that "
        "reproduces the record")
    quick_check: QuickCheck | None = Field(
        None, description="leaderboard records: the quick `protocol` and the `values` of a "
        "quick-protocol re-evaluation the tests compare against")


MAX_DEPTH = 64
"""Deepest nesting of objects and arrays in a record (committed records: 6)."""


def _suspect(node, depth: int = 0) -> bool:
    """Whether ``node`` nests :data:`MAX_DEPTH` deep or holds a non-finite float (fast)."""
    if depth >= MAX_DEPTH:
        return True
    for v in (node.values() if type(node) is dict else node):
        t = type(v)
        if t is float:
            if not -math.inf < v < math.inf:
                return True
        elif (t is dict or t is list or t is tuple) and _suspect(v, depth + 1):
            return True
    return False


def _plain(record, where: str) -> None:
    """Refuse nesting deeper than :data:`MAX_DEPTH` and a non-finite number anywhere.

    The open blocks (agent configuration, plant keywords) included, which the models accept
    with any content.
    """
    if not isinstance(record, dict | list | tuple) or not _suspect(record):
        return
    stack = [(record, 0, "")]
    while stack:  # find the field to name
        node, depth, path = stack.pop()
        if isinstance(node, float) and not math.isfinite(node):
            raise ValueError(f"{where}: {path or 'the record'} must be a finite number, got "
                             f"{node!r}")
        if isinstance(node, dict | list | tuple):
            if depth >= MAX_DEPTH:
                raise ValueError(f"{where}: {path or 'the record'} is nested more than "
                                 f"{MAX_DEPTH} levels deep")
            items = node.items() if isinstance(node, dict) else enumerate(node)
            for k, v in items:
                sub = f"{path}[{k}]" if isinstance(k, int) else f"{path}.{k}" if path else str(k)
                stack.append((v, depth + 1, sub))


def _loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif "[" in str(part) or "function-" in str(part):
            continue  # a union branch or validator tag, not a field
        else:
            out += f".{part}" if out else str(part)
    return out or "the record"


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def validate(record, where: str = "record") -> Record:
    """Validate a record against :class:`Record` strictly; ``ValueError`` naming the field.

    Strict: no conversion (a string is not a number, a float not an integer, a bool not a
    number), no NaN or infinity anywhere, every range of the models (counts and seeds
    >= 0, percentages in [0, 100], dB figures within ±:data:`MAX_DB`, ordered bands), and
    nesting at most :data:`MAX_DEPTH` deep.

    Raises
    ------
    ValueError
        One line: ``where``, the dotted field, what it must be and (shortened) what it is.
    """
    _plain(record, where)
    try:
        return Record.model_validate(record, strict=True)
    except ValidationError as exc:
        errs = exc.errors(include_url=False)
        e = errs[0]
        more = f" (and {len(errs) - 1} more error(s))" if len(errs) > 1 else ""
        msg = e["msg"][0].lower() + e["msg"][1:]
        if e["type"] == "value_error":
            msg = msg.removeprefix("value error, ")
        if e["type"] == "missing":
            raise ValueError(f"{where}: {_loc(e['loc'])} is missing{more}") from None
        raise ValueError(f"{where}: {_loc(e['loc'])}: {msg}, got {_short(e['input'])}"
                         f"{more}") from None


def json_schema() -> dict:
    """The JSON Schema (2020-12) of :class:`Record`."""
    schema = Record.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": "urn:fblin_gym:result:2", **schema}


def _schema_text() -> str:
    return json.dumps(json_schema(), indent=1, ensure_ascii=False) + "\n"


def load_schema() -> dict:
    """The committed schema (:data:`SCHEMA_FILE`)."""
    return json.loads(SCHEMA_FILE.read_text(encoding="utf-8"))


def _type_text(prop: dict) -> str:
    if "const" in prop:
        return json.dumps(prop["const"])
    if "anyOf" in prop:
        return " or ".join(_type_text(p) for p in prop["anyOf"])
    if "$ref" in prop:
        return "object"
    if prop.get("type") == "array":
        return "array"
    return str(prop.get("type", "any"))


def record_table() -> str:
    """The Markdown table of the record's top-level keys (without the markers)."""
    schema = json_schema()
    required = set(schema["required"])
    lines = ["| key | type | required | content |", "|---|---|---|---|"]
    for key, prop in schema["properties"].items():
        desc = prop.get("description", "")
        lines.append(f"| `{key}` | {_type_text(prop)} | {'yes' if key in required else ''} "
                     f"| {desc} |")
    return "\n".join(lines) + "\n"


def updated_docs(text: str) -> str:
    """``text`` with the record table between its markers replaced by :func:`record_table`."""
    start, end = f"<!-- {_MARK}:start -->", f"<!-- {_MARK}:end -->"
    if text.count(start) != 1 or text.count(end) != 1 or text.index(start) > text.index(end):
        raise ValueError(f"the document must hold one {start} … {end} pair")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{record_table()}{end}{tail}"


def check(docs: Path = DOCS_FILE) -> list[str]:
    """What is stale: the schema file and/or the record table of ``docs`` (empty: none)."""
    stale = []
    if not SCHEMA_FILE.is_file() or SCHEMA_FILE.read_text(encoding="utf-8") != _schema_text():
        stale.append(str(SCHEMA_FILE))
    text = Path(docs).read_text(encoding="utf-8")
    if updated_docs(text) != text:
        stale.append(str(docs))
    return stale


def update(docs: Path = DOCS_FILE) -> list[Path]:
    """Rewrite the schema file and the record table of ``docs``; returns the paths."""
    from .._atomic import atomic_output

    with atomic_output(SCHEMA_FILE, "w") as fh:
        fh.write(_schema_text())
    text = Path(docs).read_text(encoding="utf-8")
    with atomic_output(docs, "w") as fh:
        fh.write(updated_docs(text))
    return [SCHEMA_FILE, Path(docs)]


def main(argv: list[str] | None = None) -> int:
    """``python -m fblin_gym.benchmark.record_schema [--update | --check]``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--update", action="store_true",
                   help="rewrite the schema file and the record table of docs/protocol.md")
    g.add_argument("--check", action="store_true",
                   help="exit with status 1 if either is stale")
    a = ap.parse_args(argv)
    if a.update:
        for p in update():
            print(f"wrote {p}")
        return 0
    if a.check:
        stale = check()
        for p in stale:
            print(f"stale: {p} (python -m fblin_gym.benchmark.record_schema --update)",
                  file=sys.stderr)
        return 1 if stale else 0
    print(_schema_text(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
