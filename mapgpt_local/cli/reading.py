"""Commands that read finished runs: report, plot, view, replay."""

from __future__ import annotations

import sys
from pathlib import Path

from .options import SEED, bounded


def add_commands(sub) -> dict:
    report = sub.add_parser("report", help="runs side by side: the paper's columns, intervals, paired differences")
    report.add_argument("run_dirs", type=Path, nargs="+")
    report.add_argument("--format", default="md", choices=["md", "csv", "json"])
    report.add_argument("--output", type=Path, default=None, help="write here instead of printing")
    report.add_argument("--plot", type=Path, default=None, help="also a PNG of SR and SPL per run with intervals")
    report.add_argument("--bootstrap", type=bounded(int, 100), default=2000, help="bootstrap resamples")
    report.add_argument("--seed", type=SEED, default=0, help="bootstrap seed")

    plot = sub.add_parser("plot", help="PNG pictures of a run's episodes on their navigation graph")
    plot.add_argument("run_dir", type=Path)
    plot.add_argument("instr_ids", nargs="*", help="episode ids (default: every episode of the run)")
    plot.add_argument("--grid", action="store_true", help="also one page with every episode")
    plot.add_argument("--output", type=Path, required=True, help="folder for the PNG files")
    plot.add_argument("--data-dir", type=Path, default=None, help="the run's data directory, if it moved")

    view = sub.add_parser("view", help="one self-contained HTML page to browse a run")
    view.add_argument("run_dir", type=Path)
    view.add_argument("--output", type=Path, default=None, help="HTML file (default: RUN_DIR/view.html)")
    view.add_argument("--data-dir", type=Path, default=None, help="the run's data directory, if it moved")

    replay = sub.add_parser("replay", help="reprint a MapGPT episode step by step")
    replay.add_argument("run_dir", type=Path)
    replay.add_argument("instr_id", nargs="?", default=None, help="episode id (default: the first in the run)")
    replay.add_argument("--full", action="store_true", help="print the whole prompt of each step")
    return {"report": cmd_report, "plot": cmd_plot, "view": cmd_view, "replay": cmd_replay}


def run_episodes(run_dir: Path, data_dir: Path | None):
    """The data directory and the episodes (by id) of a finished run, from its config.json."""
    from ..data import load_episodes
    from ..rundir import read_config, run_data

    config = read_config(run_dir)
    data = run_data(run_dir, data_dir)
    episodes = load_episodes(data, config.get("dataset", "demo"), config.get("split") or "demo")
    return data, {ep.id: ep for ep in episodes}


def cmd_report(args) -> int:
    from ..report import RENDERERS, build_report

    report = build_report(args.run_dirs, samples=args.bootstrap, seed=args.seed)
    text = RENDERERS[args.format](report)
    if args.output:
        from ..rundir import atomic_write_text

        atomic_write_text(args.output, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        print(text, end="")
    if args.plot:
        from ..plots import plot_summary

        print(f"wrote {plot_summary(report, args.plot)}", file=sys.stderr)
    return 0


def cmd_plot(args) -> int:
    from ..plots import plot_run

    data, episodes = run_episodes(args.run_dir, args.data_dir)
    written = plot_run(args.run_dir, data, episodes, args.instr_ids, args.output, grid=args.grid)
    print(f"wrote {len(written)} pictures to {args.output}")
    return 0


def cmd_view(args) -> int:
    from ..rundir import atomic_write_text
    from ..view import render_view

    data, episodes = run_episodes(args.run_dir, args.data_dir)
    target = args.output or Path(args.run_dir) / "view.html"
    atomic_write_text(target, render_view(args.run_dir, data, episodes))
    print(f"wrote {target}")
    return 0


def cmd_replay(args) -> int:
    from ..replay import replay

    return replay(args.run_dir, args.instr_id, full=args.full)
