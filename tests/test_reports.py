"""report, plot and view: tables with intervals, pictures, and the HTML viewer in a
real browser."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from mapgpt_local.cli import main
from mapgpt_local.report import bootstrap_interval, build_report, render_markdown, resample_indices
from tests.conftest import require


def run_cli(*args):
    return main([*map(str, args)])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    dirs = {
        "rule": ["--backend", "rule"],
        "nomap": ["--backend", "rule", "--no-map", "--limit", "12"],
        "oracle": ["--agent", "oracle"],
        "random": ["--agent", "random"],
    }
    for name, extra in dirs.items():
        assert run_cli("run", *extra, "--output", root / name, "--quiet") == 0
    return {name: root / name for name in dirs}


def test_bootstrap_interval_is_seeded_and_sane():
    values = np.array([0.0, 100.0] * 50)
    a = bootstrap_interval(values, resample_indices(100, 2000, 1))
    b = bootstrap_interval(values, resample_indices(100, 2000, 1))
    assert a == b and a[0] < 50 < a[1] and 35 < a[0] and a[1] < 65  # mean 50, sd of the mean 5
    spread = np.linspace(0.0, 100.0, 100)
    assert bootstrap_interval(spread, resample_indices(100, 2000, 2)) != bootstrap_interval(
        spread, resample_indices(100, 2000, 1))  # the seed matters
    assert bootstrap_interval(np.full(10, 100.0), resample_indices(10, 500, 0)) == (100.0, 100.0)
    with pytest.raises(ValueError, match="resamples are of 10 episodes, values of 100"):
        bootstrap_interval(values, resample_indices(10, 500, 0))


def test_runs_without_a_model_show_no_model_settings(runs):
    report = build_report([runs["rule"], runs["random"]], samples=200, seed=0)
    assert "backend" in report.differing
    rule, random_ = report.rows
    assert rule["backend"] == "rule" and random_["backend"] is None
    assert "| random | random | - |" in render_markdown(report)


def test_a_setting_column_shows_the_value_as_recorded(runs):
    report = build_report([runs["rule"], runs["random"]], samples=200, seed=0)
    report.differing.append("stop_bias")
    report.rows[0]["stop_bias"], report.rows[1]["stop_bias"] = 0.75, 0.0
    header, _, *rows = [line.split(" | ") for line in render_markdown(report).splitlines()[:4]]
    column = header.index("stop_bias")
    assert [row[column] for row in rows] == ["0.75", "0.0"]


def test_labels_name_the_runs_in_rows_and_notes(runs):
    report = build_report([runs["rule"], runs["random"]], labels=["the rule", "a random walk"], samples=200, seed=0)
    assert [row["run"] for row in report.rows] == ["the rule", "a random walk"]
    assert any("against the rule;" in note for note in report.notes), report.notes
    twice = build_report([runs["rule"], runs["random"]], labels=["same", "same"], samples=200, seed=0)
    assert [row["run"] for row in twice.rows] == ["1:same", "2:same"]
    with pytest.raises(ValueError, match="1 labels for 2 runs"):
        build_report([runs["rule"], runs["random"]], labels=["one"], samples=200, seed=0)


def test_a_runs_interval_does_not_depend_on_the_other_runs_in_the_report(runs):
    keys = ("sr_ci_low", "sr_ci_high", "spl_ci_low", "spl_ci_high", "osr_ci_low", "osr_ci_high")
    alone = build_report([runs["random"]], samples=500, seed=3).rows[0]
    for others in ([runs["oracle"]], [runs["oracle"], runs["rule"]]):
        row = build_report([*others, runs["random"]], samples=500, seed=3).rows[-1]
        assert {k: row[k] for k in keys} == {k: alone[k] for k in keys}
    assert alone["sr_ci_low"] < alone["sr_ci_high"]  # not a degenerate interval that is equal anyway


def test_report_side_by_side_with_intervals_and_paired_differences(runs):
    report = build_report([runs["oracle"], runs["random"]], samples=1000, seed=0)
    oracle, random_ = report.rows
    assert oracle["sr"] == 100 and (oracle["sr_ci_low"], oracle["sr_ci_high"]) == (100.0, 100.0)
    assert random_["sr"] < 100 and random_["sr_ci_low"] <= random_["sr"] <= random_["sr_ci_high"]
    # random is worse than the oracle on these 21 episodes, and the paired interval says so
    assert random_["sr_diff"] == pytest.approx(random_["sr"] - 100)
    assert random_["sr_diff_ci_high"] < 0
    assert "agent" in report.differing
    text = render_markdown(report)
    assert "| run | agent | n | NE | OSR | SR | SPL |" in text and "Paired differences against oracle" in text
    assert "*" in text.split("Paired differences")[1]
    assert build_report([runs["oracle"], runs["random"]], samples=1000, seed=0).rows == report.rows


def test_ne_and_ndtw_carry_intervals_in_their_own_units(runs):
    report = build_report([runs["oracle"], runs["random"]], samples=1000, seed=0)
    oracle, random_ = report.rows
    assert oracle["ne"] == 0 and (oracle["ne_ci_low"], oracle["ne_ci_high"]) == (0.0, 0.0)
    assert random_["ne_ci_low"] < random_["ne"] < random_["ne_ci_high"]  # metres, not scaled as a rate
    assert random_["ne_ci_high"] < 100 and random_["ndtw_ci_low"] < random_["ndtw"] <= random_["ndtw_ci_high"] <= 100
    assert random_["ne_diff"] == pytest.approx(random_["ne"]) and random_["ne_diff_ci_low"] > 0
    assert random_["ndtw_diff"] == pytest.approx(random_["ndtw"] - oracle["ndtw"]) and random_["ndtw_diff_ci_high"] < 0
    text = render_markdown(report)
    assert f"| {random_['ne']:.2f} [{random_['ne_ci_low']:.2f}, {random_['ne_ci_high']:.2f}] |" in text
    assert "| run | ΔSR | ΔOSR | ΔSPL | ΔNE | ΔnDTW |" in text


def test_runs_with_other_episodes_are_compared_on_the_common_ones(runs):
    report = build_report([runs["rule"], runs["nomap"]], samples=200)
    assert len(report.common) == 12 and all(r["n"] == 12 for r in report.rows)
    assert any("compared on the 12 episodes every run finished" in n for n in report.notes)
    assert set(report.differing) >= {"no_map", "limit"}


def test_report_formats_from_the_command_line(runs, tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert run_cli("report", runs["rule"], runs["random"], "--format", "csv", "--output", out,
                   "--plot", tmp_path / "summary.png") == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert len(rows) == 2
    for key in ("sr_ci_low", "sr_ci_high", "osr_ci_low", "osr_ci_high", "spl_ci_low", "spl_ci_high",
                "sr_diff", "sr_diff_ci_low", "tokens_in_per_step", "parse_failures"):
        assert key in rows[0]
    assert rows[1]["sr_diff"] != "" and rows[0]["parse_failures"] == "0"
    assert rows[0]["tokens_in_per_step"] == ""  # the rule backend counts words: no figure in a token column
    _png_not_blank(tmp_path / "summary.png")
    assert run_cli("report", runs["rule"], "--format", "json") == 0
    data = json.loads(capsys.readouterr().out)
    assert data["episodes"] == 21 and data["runs"][0]["sr"] == pytest.approx(
        json.loads((runs["rule"] / "metrics.json").read_text())["sr"])
    assert run_cli("report", tmp_path / "nothing") == 2


def _png_not_blank(path):
    from PIL import Image

    image = np.asarray(Image.open(path).convert("L"), dtype=float)
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert image.std() > 5, f"{path} looks blank"


def test_plot_pictures_per_episode_and_a_grid(runs, tmp_path):
    require("matplotlib", extra="report")
    assert run_cli("plot", runs["rule"], "1_0", "2_0", "--grid", "--output", tmp_path / "pics") == 0
    names = sorted(p.name for p in (tmp_path / "pics").glob("*.png"))
    assert names == ["1_0.png", "2_0.png", "grid.png"]
    for name in names:
        _png_not_blank(tmp_path / "pics" / name)
    assert run_cli("plot", runs["rule"], "nope", "--output", tmp_path / "x") == 2


def test_plot_separates_floors(real_data, tmp_path):
    require("matplotlib", extra="report")
    from mapgpt_local.plots import floors

    # three storeys (about -1.5, 1.5 and 4.5 m) joined by stairs; one storey; two storeys
    for scan, storeys in (("1LXtFkjw3qL", 3), ("17DRP5sb8fy", 1), ("29hnd4uzFmX", 2)):
        graph = real_data.graphs[scan]
        groups = floors(graph)
        assert len(groups) == storeys, scan
        assert sorted(v for g in groups for v in g) == sorted(graph.positions)
        medians = [float(np.median([graph.positions[v][2] for v in g])) for g in groups]
        assert medians == sorted(medians) and all(b - a > 2.0 for a, b in zip(medians, medians[1:]))


def test_view_is_one_self_contained_file(runs, tmp_path):
    target = tmp_path / "v.html"
    assert run_cli("view", runs["rule"], "--output", target) == 0
    page = target.read_text()
    assert page.count('class="episode-row"') == 21 and page.count("<svg") == 21
    assert "<script>" in page and "<style>" in page
    for fetching in ("src=", "<link", "href=\"http", "@import", "url("):
        assert fetching not in page, fetching


def _browser():
    for name in ("chromium-headless-shell", "chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("MAPGPT_REQUIRE_BROWSER") == "1":
        pytest.fail("a headless Chromium is required here (MAPGPT_REQUIRE_BROWSER=1)")
    pytest.skip("no headless Chromium (apt-get install chromium-headless-shell)")


def test_view_renders_in_a_real_browser(runs, tmp_path):
    browser = _browser()
    target = tmp_path / "v.html"
    assert run_cli("view", runs["rule"], "--output", target) == 0
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files"]
    dom = subprocess.run([browser, *flags, "--dump-dom", target.as_uri()], capture_output=True, text=True,
                         timeout=120).stdout
    assert 'data-ready="1"' in dom  # the page's script ran
    assert "21 of 21 episodes" in dom
    assert dom.count('class="episode-row"') == 21
    first = json.loads(next((runs["rule"] / "episodes").glob("1_0.json")).read_text())["steps"][0]
    assert first["raw"].splitlines()[0] in dom  # a step's answer
    assert dom.count('class="agent-path"') >= 21 and 'class="gt-path"' in dom
    shot = tmp_path / "shot.png"
    subprocess.run([browser, *flags, f"--screenshot={shot}", "--window-size=1200,900", target.as_uri()],
                   capture_output=True, timeout=120)
    _png_not_blank(shot)
