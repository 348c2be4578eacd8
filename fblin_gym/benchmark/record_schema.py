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
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DOCS_FILE", "SCHEMA_FILE", "Record", "check", "json_schema", "load_schema",
           "record_table", "update", "updated_docs"]

SCHEMA_FILE = Path(__file__).with_name("record.schema.json")
"""The committed JSON Schema of a result record (package data)."""
DOCS_FILE = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
"""The document holding the generated record table (in a source checkout)."""
_MARK = "record-table"

Num = float | None
Band = Annotated[list[float], Field(min_length=2, max_length=2,
                                    description="(low, high] frequencies [Hz]")]


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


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
    n_random: int
    seed: int
    corners: list[dict[str, float]]


class Protocol(_Open):
    """The distortion protocol the record was scored with."""

    name: str
    n_realisations: int
    n_periods: int
    n_transient: int = 1
    seed: int
    band: Band
    extended_band: Band | None = None
    resonance_band: Band | None = None
    n_points: int | None = None
    rms: Num = None
    sine_seconds: Num = None
    sine_transient_seconds: Num = None
    robustness: RobustnessSet | None = None
    perturbation: dict[str, Band] | None = Field(
        None, description="parameter -> (low, high) factor range of the drawn plants")


class BandFigures(_Open):
    """Distortion figures over a band (every one ``null`` over an empty line set)."""

    n_excited: int | None = None
    n_odd: int | None = None
    n_even: int | None = None
    p_exc: Num = None
    p_odd: Num = None
    p_even: Num = None
    p_det: Num = None
    p_noise: Num = None
    p_noise_odd: Num = None
    p_noise_even: Num = None
    p_noise_exc: Num = None
    d_odd: Num = None
    d_even: Num = None
    d_tot: Num = None
    dnr_tot: Num = None
    dnr_odd: Num = None
    dnr_even: Num = None
    output_level_db: Num = None
    noise_level_db: Num = None
    d_odd_dbmean: Num = None
    d_even_dbmean: Num = None
    d_tot_dbmean: Num = None
    dnr_tot_dbmean: Num = None
    dnr_odd_dbmean: Num = None
    dnr_even_dbmean: Num = None
    suppression_odd: Num = None
    suppression_even: Num = None
    suppression_tot: Num = None
    suppression_odd_dbmean: Num = None
    suppression_even_dbmean: Num = None
    suppression_tot_dbmean: Num = None
    linear_dynamics_deviation_db: Num = None
    score: Num = Field(None, description="linearisation score (power mean); recomputed from "
                       "the figures when read, never trusted")
    score_std: Num = Field(None, description="standard uncertainty of `score`")
    score_dbmean: Num = Field(None, description="linearisation score (line-dB mean)")
    score_dbmean_std: Num = Field(None, description="standard uncertainty of `score_dbmean`")


class BandSummary(BandFigures):
    """A ``summary.<band>`` block: the band, its figures and open loop's."""

    band: Band
    open_loop: BandSummary | None = None


class ScoringBand(BandSummary):
    """``summary.scoring``: the leaderboard's ranking figures are numbers."""

    d_tot: float
    linear_dynamics_deviation_db: float


class Summary(BaseModel):
    """Distortion summary per band; robustness records add ``mean`` and ``worst_plant``."""

    model_config = ConfigDict(extra="allow")
    __pydantic_extra__: dict[str, BandSummary]

    scoring: ScoringBand
    mean: BandFigures | None = Field(None, description="robustness: means over the plants")
    worst_plant: str | None = Field(None, description="robustness: the plant of worst D_tot")


class Table33(_Open):
    """Thesis Table 3.3 figures of an agent with a filtered output."""

    measured_output_rms_m: float
    mpc_error_rms_m: float
    mpc_error_pct: float
    ukf_error_rms_m: float
    ukf_error_pct: float


class SignalMetrics(_Open):
    """Signal metrics over the steady periods."""

    linear_tracking_error_pct: Num
    effort_rms_ratio: Num
    u_max_abs: float
    clipped_pct: float
    terminated: bool
    terminated_at_step: int | None = None
    terminated_rows: list[int] | None = None
    n_clipped: int | None = None
    output_rms_m: Num = None
    true_output_rms_m: Num = None
    samples_scored: int | None = None


class Metrics(SignalMetrics):
    """The agent's signal metrics and timing."""

    agent_us_per_step: Num
    agent_seconds: Num = None
    agent_time: str | None = None
    rollout_seconds: Num = None
    table_3_3: Table33 | None = None


class SineFigures(_Open):
    """Figures of the sine test."""

    tracking_error_pct: Num
    u_max_abs: float | None = None
    output_rms_m: Num = None
    terminated: bool | None = None
    terminated_at_step: int | None = None
    filtered_tracking_error_pct: Num = None
    observer_error_pct: Num = None


class Sine(SineFigures):
    """The sine test of the agent, with open loop's."""

    amplitude: float
    amplitude_unit: str | None = None
    frequency: float
    seconds: float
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

    agent_us_per_step: Num = None


class Plant(_Open):
    """One plant of a robustness record."""

    name: str
    params: dict[str, float]
    scoring: BandFigures
    open_loop_d_tot: Num = None
    open_loop: BandFigures | None = Field(
        None, description="open loop's figures on the plant the score is computed from")
    metrics: PlantMetrics
    sine: SineFigures | None = None


class Machine(_Open):
    """The machine of the run."""

    platform: str
    cpu_count: int | None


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
    seed: int | None = None
    total_timesteps: int | None = None
    status: str | None = None
    run_config: str | None = None
    train_seconds: Num = None
    wall_seconds: Num = None
    privileged: list[str] | None = Field(
        None, description="information used in training only (e.g. the reward from the "
        "noise-free output); older records: the environment's reward")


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

    model_config = ConfigDict(extra="forbid", title="fblin_gym.result")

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
    summary_periods: int | None = Field(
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
    wall_seconds: float = Field(description="wall time of the whole evaluation [s]")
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
        "`privileged` (information used in training only) (`null` for other agents)")
    reproduce: Reproduce | None = Field(
        None, description="leaderboard records: the `fblin-gym evaluate` `command` that "
        "reproduces the record")
    quick_check: QuickCheck | None = Field(
        None, description="leaderboard records: the quick `protocol` and the `values` of a "
        "quick-protocol re-evaluation the tests compare against")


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
