"""Runs side by side: the paper's table columns, bootstrap intervals, paired differences.

``mapgpt-local report RUN_DIR [RUN_DIR ...]`` reads each run's ``config.json`` and
``preds.jsonl`` (so any finished or merged run can be re-reported), keeps the
episodes every run finished, and writes one row per run: NE, OSR, SR, SPL, nDTW,
backtracking ratio, correction rate, tokens in/out per step, seconds per step and
parse failures, with the settings that differ between the runs as columns.

Intervals are 95% percentile bootstraps over episodes (seeded). Every row and every
difference uses the same resamples of the common episodes, drawn from the seed and
their number only, so a run's interval does not move with the other runs in the
report (and paired comparisons use common random numbers). When runs share
episodes, each run after the first gets the paired difference to the first run
(per episode, then averaged) and its interval: a difference whose interval
excludes 0 is significant at that level.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import MapGPTError
from .metrics import LABELS, PERCENT_KEYS, aggregate
from .provenance import describe
from .rundir import dump_json
from .runlog import EpisodeRow, RunLog, run_figures

INTERVAL_KEYS = ("ne", "osr", "sr", "spl", "ndtw")
# the paired-difference columns, in the order the paper's tables are read
DIFFERENCE_KEYS = ("sr", "osr", "spl", "ne", "ndtw")
DIFFERENCE_HEADER = " | ".join(f"Δ{LABELS[k]}" for k in DIFFERENCE_KEYS)
# metres and seconds are read to the centimetre and centisecond; rates to a tenth of a point
TWO_DIGIT_KEYS = ("ne", "seconds_per_step")
SHOWN = ("ne", "osr", "sr", "spl", "ndtw", "backtrack_ratio", "correction_rate", "tokens_in_per_step",
         "tokens_out_per_step", "seconds_per_step", "parse_failures")
# identity keys that say nothing a reader compares runs by
QUIET_KEYS = {"merged_from", "data_files", "bboxes", "prompt_files", "grammar_files", "completion_layout",
              "model_digest", "captions_file", "script_digest", "mmproj_digest", "version", "shard", "code"}
# settings of the language model: a run whose agent calls none (random, oracle, shortest) shows "-" there,
# not the defaults its config happens to hold
MODEL_KEYS = {"backend", "model", "model_name", "model_path", "context_size", "n_ctx", "lora", "lora_digest", "lora_path", "threads",
              "temperature", "max_tokens", "chat_format", "grammar_engine", "base_url", "endpoint", "server_dialect",
              "mmproj", "response_format", "weight_layout", "forced_tokens", "stop_bias", "system", "script"}


@dataclass
class Run:
    log: RunLog
    label: str = ""

    @classmethod
    def load(cls, path: Path) -> "Run":
        log = RunLog.load(path)
        return cls(log, log.path.name)

    @property
    def path(self) -> Path:
        return self.log.path

    @property
    def config(self) -> dict:
        return self.log.config

    @property
    def rows(self) -> dict[str, EpisodeRow]:
        return self.log.rows


def resample_indices(n: int, samples: int, seed: int) -> np.ndarray:
    """``samples`` bootstrap resamples of ``n`` episodes (rows of indices), from the seed alone."""
    return np.random.default_rng(seed).integers(0, n, size=(samples, n)) if n else np.zeros((samples, 0), int)


def bootstrap_interval(values: np.ndarray, resamples: np.ndarray) -> tuple[float, float]:
    """95% percentile interval of the mean of ``values`` over the episode ``resamples``."""
    if len(values) == 0:
        return (0.0, 0.0)
    if resamples.shape[1] != len(values):
        raise ValueError(f"resamples are of {resamples.shape[1]} episodes, values of {len(values)}")
    means = values[resamples].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


AGENT_SHOWN = ("tokens_in_per_step", "tokens_out_per_step", "seconds_per_step", "parse_failures")


def code_of(rows: list[EpisodeRow], config: dict) -> str:
    """The code that made these rows (each row records its own; rows made before rows
    did fall back to the run's config), several joined by ``, ``."""
    made = dict.fromkeys(describe(r.code or config.get("code")) for r in rows)
    return ", ".join(made)


def agent_figures(rows: list[EpisodeRow]) -> dict:
    """The MapGPT figures of the run summary; None for runs without model calls, and
    token columns None where the backend counted words (rule, scripted)."""
    figures = run_figures(rows)
    shown = {k: figures[k] if figures["llm_calls"] else None for k in AGENT_SHOWN}
    if figures["token_unit"] != "tokens":
        shown["tokens_in_per_step"] = shown["tokens_out_per_step"] = None
    return shown


@dataclass
class Report:
    runs: list[Run]
    common: list[str]
    rows: list[dict] = field(default_factory=list)
    differing: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def build_report(run_dirs: list[Path], *, labels: list[str] | None = None, samples: int = 2000,
                 seed: int = 0) -> Report:
    """The runs side by side, paired on the episodes all of them finished; ``labels``
    name the runs in the rows and notes (by default their folders' names)."""
    runs = [Run.load(d) for d in run_dirs]
    if labels is not None:
        if len(labels) != len(runs):
            raise ValueError(f"{len(labels)} labels for {len(runs)} runs")
        for r, label in zip(runs, labels):
            r.label = label
    names = [r.label for r in runs]
    if len(set(names)) < len(names):  # two runs of one name: label by position
        for i, r in enumerate(runs):
            r.label = f"{i + 1}:{r.label}"
    order = list(runs[0].rows)
    common_set = set(order).intersection(*(set(r.rows) for r in runs[1:]))
    common = [i for i in order if i in common_set]
    if not common:
        raise MapGPTError("the runs share no episode: nothing to compare")
    report = Report(runs, common)
    sizes = {r.label: len(r.rows) for r in runs}
    if any(n != len(common) for n in sizes.values()):
        report.notes.append(f"compared on the {len(common)} episodes every run finished "
                            f"(finished: {', '.join(f'{k} {v}' for k, v in sizes.items())})")
    keys = sorted({k for r in runs for k in r.config} - QUIET_KEYS)
    report.differing = [k for k in keys if len({json.dumps(r.config.get(k), sort_keys=True) for r in runs}) > 1]
    resamples = resample_indices(len(common), samples, seed)
    base_values = None
    for i, run in enumerate(runs):
        scored = [run.rows[e].scores for e in common]
        row: dict = {"run": run.label, "path": str(run.path), "n": len(common),
                     "code": code_of([run.rows[e] for e in common], run.config)}
        calls_model = run.config.get("agent", "mapgpt") == "mapgpt"
        row.update({k: run.config.get(k) if calls_model or k not in MODEL_KEYS else None for k in report.differing})
        metrics = aggregate(scored)
        row.update({k: metrics[k] for k in ("ne", "osr", "sr", "spl", "ndtw", "backtrack_ratio", "correction_rate")})
        row.update(agent_figures([run.rows[e] for e in common]))
        values = {k: np.array([(100.0 if k in PERCENT_KEYS else 1.0) * float(s[k]) for s in scored])
                  for k in INTERVAL_KEYS}
        for k in INTERVAL_KEYS:
            row[f"{k}_ci_low"], row[f"{k}_ci_high"] = bootstrap_interval(values[k], resamples)
        if i == 0:
            base_values = values
        else:
            for k in INTERVAL_KEYS:
                diff = values[k] - base_values[k]
                row[f"{k}_diff"] = float(diff.mean())
                row[f"{k}_diff_ci_low"], row[f"{k}_diff_ci_high"] = bootstrap_interval(diff, resamples)
        report.rows.append(row)
    if len(runs) > 1:
        report.notes.append(f"differences are paired, per episode, against {runs[0].label}; "
                            f"intervals: 95% bootstrap over episodes ({samples} resamples, seed {seed})")
    else:
        report.notes.append(f"intervals: 95% bootstrap over episodes ({samples} resamples, seed {seed})")
    return report


def _digits(key: str) -> int:
    return 2 if key in TWO_DIGIT_KEYS else 1


def _fmt(value, digits: int | None = 1) -> str:
    """A cell; ``digits=None`` shows a value as recorded (a setting: rounding would
    show a stop bias of 0.75 as 0.8)."""
    if value is None:
        return "-"
    if isinstance(value, float) and digits is not None:
        return f"{value:.{digits}f}"
    return str(value)


def difference_cell(row: dict, key: str) -> str:
    """A row's paired difference in ``key`` with its interval, starred when it excludes 0."""
    low, high = row[f"{key}_diff_ci_low"], row[f"{key}_diff_ci_high"]
    star = "*" if low > 0 or high < 0 else ""
    d = _digits(key)
    return f"{row[key + '_diff']:+.{d}f} [{low:+.{d}f}, {high:+.{d}f}]{star}"


def render_markdown(report: Report) -> str:
    header = ["run", *report.differing, "n", *(LABELS[k] for k in SHOWN), "code"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in report.rows:
        cells = [row["run"], *(_fmt(row[k], digits=None) for k in report.differing), str(row["n"])]
        for k in SHOWN:
            if k in INTERVAL_KEYS:
                d = _digits(k)
                cells.append(f"{row[k]:.{d}f} [{row[k + '_ci_low']:.{d}f}, {row[k + '_ci_high']:.{d}f}]")
            else:
                cells.append(_fmt(row[k], _digits(k)))
        cells.append(row["code"])
        lines.append("| " + " | ".join(cells) + " |")
    if len(report.rows) > 1:
        base = report.rows[0]["run"]
        lines += ["", f"Paired differences against {base} (per episode; 95% interval; * when it excludes 0):", "",
                  f"| run | {DIFFERENCE_HEADER} |", "|---|" + "---|" * len(DIFFERENCE_KEYS)]
        for row in report.rows[1:]:
            cells = [row["run"], *(difference_cell(row, k) for k in DIFFERENCE_KEYS)]
            lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"- {n}" for n in report.notes]
    return "\n".join(lines) + "\n"


def render_csv(report: Report) -> str:
    columns = list(dict.fromkeys(k for row in report.rows for k in row))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in report.rows:
        writer.writerow({k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in row.items()})
    return buf.getvalue()


def render_json(report: Report) -> str:
    return dump_json({"episodes": len(report.common), "differing_settings": report.differing,
                      "notes": report.notes, "runs": report.rows}, indent=2) + "\n"


RENDERERS = {"md": render_markdown, "csv": render_csv, "json": render_json}
