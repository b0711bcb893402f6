"""The experiment report: every figure for a full experiment folder, the verdict table as
metrics.json states it (never "better" for equal values), the plain reduction sentences, no
string of the data reaching the page unescaped, and ``dlirl report OUT``."""

from __future__ import annotations

import copy
import json
import re
from html.parser import HTMLParser
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dlirl.cli import main
from dlirl.culture.profile import profile
from dlirl.data.dataset import Dataset, DatasetMeta, RecordingMeta, assign_lanes, sort_tracks
from dlirl.report.html import FIGURES, render_html, render_report

M1, M2 = "wasserstein.vx", "ttc.paper_wasserstein"
CROSS = "cross-cultural (state)"
HOSTILE = "t'><script>alert(1)</script><i x='"


# ---------------------------------------------------------------------------- fixtures
def _stat(mean: float, lo: float, hi: float) -> dict[str, Any]:
    return {"mean": mean, "std": (hi - lo) / 4, "n": 2, "values": [lo, hi], "lo": lo, "hi": hi}


def _amount(fraction: float | None, vehicles: float, km: float,
            metrics: dict[str, Any]) -> dict[str, Any]:
    return {"fraction": fraction, "vehicles": vehicles, "km": km, "samples": 10 * vehicles,
            "seeds": [0, 1], "metrics": metrics}


def make_doc(target: str = "china", cross: str = CROSS, m1: str = M1) -> dict[str, Any]:
    """A hand-built metrics.json: one target, the log and the idm agents settings."""
    direct = cross.replace("cross-cultural", "direct") if "cross-cultural" in cross else \
        "direct (state)"
    by_label = {
        direct: {"none": _amount(None, 0, 0.0, {m1: _stat(2.0, 1.8, 2.2),
                                                 M2: _stat(0.5, 0.4, 0.6)})},
        cross: {"f=0.0133": _amount(0.0133, 2, 1.1, {m1: _stat(1.0, 0.9, 1.1),
                                                      M2: _stat(0.5, 0.45, 0.55)}),
                "f=0.022": _amount(0.022, 3, 1.7, {m1: _stat(0.9, 0.8, 1.0),
                                                    M2: _stat(0.45, 0.4, 0.5)})},
        "localized LSTM": {"f=0.0133": _amount(0.0133, 2, 1.1, {m1: _stat(3.0, 2.5, 3.5),
                                                                 M2: _stat(0.9, 0.8, 1.0)}),
                           "f=1": _amount(1.0, 150, 80.0, {m1: _stat(0.5, 0.45, 0.55),
                                                           M2: _stat(0.3, 0.25, 0.35)})},
        "calibrated IDM": {"f=0.0133": _amount(0.0133, 2, 1.1, {m1: _stat(1.05, 0.9, 1.2),
                                                                 M2: _stat(0.6, 0.5, 0.7)})},
    }
    by_label[f"{direct} | idm agents"] = copy.deepcopy(by_label[direct])
    by_label[f"{cross} | idm agents"] = copy.deepcopy(by_label[cross])
    verdict = {"vs_direct": "better", "vs_idm": "indistinguishable",
               "vs_localized_full": "worse"}
    return {
        "config": {"name": "hand-built", "source": {"name": "germany"}, "seeds": [0, 1]},
        "targets": [target],
        "headline_metrics": [m1, M2],
        "metric_info": {m1: {"unit": "m/s", "lower_is_better": True, "kind": "distance",
                             "description": "W1 distance of the speeds"},
                        M2: {"unit": "s", "lower_is_better": True, "kind": "distance",
                             "description": "W1 distance of TTC"}},
        "aggregates": {target: by_label},
        "applicable_metrics": {target: [m1, M2]},
        "verdicts": {target: {cross: {"f=0.0133": {m1: verdict, M2: {
            "vs_direct": "indistinguishable", "vs_idm": "better",
            "vs_localized_full": "worse"}}}}},
        "data_dependence_reduction": {target: {"state": {
            m1: {"reached": False, "fraction": None, "percent": None, "vehicles": None,
                 "km": None, "localized_needed": None, "margin": 0.1, "note": ""},
            M2: {"reached": True, "fraction": 0.022, "percent": 97.8, "vehicles": 3,
                 "km": 1.7, "localized_needed": {"fraction": 0.5, "vehicles": 75, "km": 40.0},
                 "margin": 0.1, "note": ""}}}},
        "findings": {target: ["Cross-cultural deployment halves the speed error of direct "
                              "deployment."]},
        "culture_vectors": {"source": {"state": {"ax": [0.1] * 12}},
                            "targets": {target: {"state": {"ax": [0.2] * 12}}}},
        "runs": [],
    }


def _drives(n_egos: int = 6, seconds: float = 20.0) -> pd.DataFrame:
    """Logged drives at 5 Hz on a three-lane road, constant speeds, ego 3 changes lanes."""
    t = np.arange(round(seconds * 5) + 1) / 5.0
    parts = []
    for i in range(n_egos):
        v = 15.0 + 2.0 * i
        y = np.full(t.size, 1.875 + 3.75 * (i % 2))
        if i == 3:
            y = y - 3.75 / (1 + np.exp(-(t - 10.0)))
        parts.append(pd.DataFrame({
            "recording_id": "r1", "track_id": i + 1, "frame": np.arange(t.size), "t": t,
            "x": 20.0 * i + v * t, "y": y, "vx": v, "vy": np.gradient(y, 0.2),
            "ax": 0.1 * np.sin(t + i), "ay": np.gradient(np.gradient(y, 0.2), 0.2),
            "length": 4.0, "width": 1.8, "vehicle_class": "car",
            "lane_id": assign_lanes(y, (7.5, 3.75, 0.0, -3.75)), "ttc_front": 8.0 + i}))
    return sort_tracks(pd.concat(parts, ignore_index=True))


def _profile_json(df: pd.DataFrame) -> dict[str, Any]:
    meta = DatasetMeta(source_format="test", culture="testland", recordings={
        "r1": RecordingMeta(frame_rate=5.0, lane_boundaries=(7.5, 3.75, 0.0, -3.75),
                            road_length=1000.0, speed_limit=None, x_start=0.0)})
    return profile(Dataset(tracks=df.drop(columns=["ttc_front"]), meta=meta)).to_json()


def full_experiment(out: Path, doc: dict[str, Any]) -> Path:
    """An experiment folder with every input of every figure: the reference profile and
    drives, and per run its profile.json and rollouts/tracks.parquet."""
    target = doc["targets"][0]
    logs = _drives()
    (out / "cache" / "reference").mkdir(parents=True)
    (out / "cache" / "reference" / f"{target}.json").write_text(json.dumps(_profile_json(logs)))
    logs.to_parquet(out / "cache" / "reference" / f"{target}.parquet")
    runs = [("direct", "state", None, "direct (state)", 1.0),
            ("cross", "state", 0.0133, CROSS, 1.1), ("cross", "state", 0.022, CROSS, 0.9),
            ("localized", None, 0.3, "localized LSTM", 0.8),
            ("localized", None, 1.0, "localized LSTM", 1.2)]
    for i, (scheme, cumulants, fraction, label, speed) in enumerate(runs):
        key = f"run{i}"
        rollout = logs.assign(x=logs["x"] * speed, vx=logs["vx"] * speed)
        (out / "runs" / key / "rollouts").mkdir(parents=True)
        rollout.to_parquet(out / "runs" / key / "rollouts" / "tracks.parquet")
        (out / "runs" / key / "profile.json").write_text(json.dumps(_profile_json(rollout)))
        doc["runs"].append({"key": key, "label": label, "run": {
            "target": target, "scheme": scheme, "cumulants": cumulants, "mode": None,
            "fraction": fraction, "vehicles": None, "seed": 0, "agents": "log"}})
    (out / "metrics.json").write_text(json.dumps(doc))
    return out


class Page(HTMLParser):
    """Elements, attributes and the figure sections of a page."""

    def __init__(self, text: str) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: set[str] = set()
        self.attrs: list[tuple[str, str]] = []
        self.sections: dict[str, list[str]] = {}  # figure id -> tags inside it
        self.text: list[str] = []
        self._open: list[str] = []
        self.feed(text)
        self.close()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.add(tag)
        self.attrs += [(k, v or "") for k, v in attrs]
        d = dict(attrs)
        if tag == "section" and (d.get("id") or "").startswith("fig-"):
            self._open.append(str(d["id"]))
            self.sections[str(d["id"])] = []
        elif self._open:
            self.sections[self._open[-1]].append(tag)
            if tag == "p" and "missing" in (d.get("class") or ""):
                self.sections[self._open[-1]].append("missing")

    def handle_data(self, data: str) -> None:
        self.text.append(data)

    def handle_endtag(self, tag: str) -> None:
        if tag == "section" and self._open:
            self._open.pop()


TEMPLATE = (resources.files("dlirl.report") / "templates" / "report.html.j2").read_text()
TEMPLATE_TAGS = set(re.findall(r"<([a-z][a-z0-9]*)", TEMPLATE))
TEMPLATE_ATTRS = set(re.findall(r"\s([a-z-]+)='", TEMPLATE))


def _cell(page: str, scheme: str, amount: str, column: int) -> str:
    """The HTML of the column-th metric cell of the first row with that scheme and amount."""
    row = re.search(rf"<tr><td>{re.escape(scheme)}</td><td>{re.escape(amount)}</td>(.*?)</tr>",
                    page, re.S)
    assert row is not None, (scheme, amount)
    return re.findall(r"<td class='num'>(.*?)</td>", row.group(1), re.S)[2 + column]


# -------------------------------------------------------------------------------- tests
def test_every_figure_is_drawn_for_a_full_experiment_folder(tmp_path: Path) -> None:
    out = full_experiment(tmp_path, make_doc())
    page_text = render_report(out).read_text()
    page = Page(page_text)
    for fid in FIGURES:
        sid = "fig-culture_vectors" if fid == "culture_vectors" else f"fig-{fid}-0"
        assert "img" in page.sections[sid] and "missing" not in page.sections[sid], fid
    assert page_text.count("data:image/png;base64,") == len(FIGURES)
    assert "http://" not in page_text and "https://" not in page_text  # self-contained


def test_missing_pieces_say_not_available_instead_of_crashing(tmp_path: Path) -> None:
    doc = make_doc()
    (tmp_path / "metrics.json").write_text(json.dumps(doc))  # no run folders, no reference
    page = Page(render_report(tmp_path).read_text())
    for fid in ("sample_case", "densities", "lane_change", "styles", "ttc"):
        assert "missing" in page.sections[f"fig-{fid}-0"], fid
    # drawn from metrics.json alone
    assert "img" in page.sections["fig-data_efficiency-0"]
    assert "img" in page.sections["fig-culture_vectors"]


def test_verdict_table_shows_mean_interval_and_the_stated_verdicts() -> None:
    page = render_html(make_doc(), {})
    cell = _cell(page, CROSS, "1.33 %", 0)
    assert cell.startswith("1 <span class='interval'>[0.9, 1.1]</span>")
    assert re.findall(r"<span class='v (\w+)'>(.*?)</span>", cell) == [
        ("better", "+D"), ("indistinguishable", "≈I"), ("worse", "−L")]
    # the second metric has its own verdicts; where metrics.json states none, no mark
    assert re.findall(r"class='v (\w+)'", _cell(page, CROSS, "1.33 %", 1)) == [
        "indistinguishable", "better", "worse"]
    assert "class='v" not in _cell(page, CROSS, "2.2 %", 0)
    # both agents settings, the logged traffic first; no one-step "beats" sentences
    assert page.index("Other traffic replayed from the logs") < page.index(
        "Reactive IDM followers around the ego")
    assert "beats" not in page
    assert "Cross-cultural deployment halves the speed error" in page  # the findings


def test_equal_values_are_never_rendered_better() -> None:
    doc = make_doc()
    by_label = doc["aggregates"]["china"]
    same = by_label["direct (state)"]["none"]["metrics"][M1]
    by_label[CROSS]["f=0.0133"]["metrics"][M1] = dict(same)
    cell = _cell(render_html(doc, {}), CROSS, "1.33 %", 0)
    assert "class='v better'" not in cell  # metrics.json said "better": equal values are not
    assert "<span class='v indistinguishable'>≈D</span>" in cell
    doc["verdicts"]["china"][CROSS]["f=0.0133"][M1]["vs_direct"] = "indistinguishable"
    assert "class='v better'" not in _cell(render_html(doc, {}), CROSS, "1.33 %", 0)


def test_reduction_reached_false_is_said_plainly() -> None:
    page = render_html(make_doc(), {})
    assert ("wasserstein.vx: not reached. Cross-cultural deployment (state) does not come "
            "within 10 % of the localized LSTM with 100 % of the data at any tested amount."
            ) in page
    assert ("ttc.paper_wasserstein: reached. Cross-cultural deployment (state) comes within "
            "10 % of the localized LSTM with 100 % of the data from 2.2 % (3 vehicles, 1.70 km) "
            "of the target data: a data-dependence reduction of 97.8 %. The localized LSTM "
            "needs 50 % (75 vehicles, 40.00 km) for the same.") in page


def _assert_safe(page: str, target: str, *raw: str) -> None:
    parsed = Page(page)
    assert parsed.tags <= TEMPLATE_TAGS
    assert {k for k, _ in parsed.attrs} <= TEMPLATE_ATTRS
    for _, value in parsed.attrs:
        assert not any(r in value for r in (target, *raw)), value
    assert f"Target: {target}" in parsed.text  # shown whole, as text


def test_hostile_names_reach_the_page_only_escaped(tmp_path: Path) -> None:
    label, metric = "<script>alert(2)</script> (x'y\")", "m\"><script>alert(3)</script>"
    (tmp_path / "metrics.json").write_text(json.dumps(make_doc(HOSTILE, label, metric)))
    page = render_report(tmp_path).read_text()
    assert "<script" not in page.lower()
    _assert_safe(page, HOSTILE, label, metric)
    # every attribute value is quoted with ' and holds neither quote
    for value in re.findall(r"\s[a-z-]+='([^']*)'", page):
        assert '"' not in value and "<" not in value
    assert "Target: t&#39;&gt;&lt;script&gt;alert(1)&lt;/script&gt;&lt;i x=&#39;" in page


#: Pieces of markup an attacker would try, mixed with random text by the property test.
FRAGMENTS = ["<script>", "</script>", "<img src=x onerror=alert(1)>", "<svg onload=alert(1)>",
             "' onclick='x", '" onclick="x', "<!--", "-->", "</td></tr>", "&amp;", "&#39;",
             "{{ 7*7 }}", *"ab <>'\"&;=/"]
NAMES = st.one_of(st.text(max_size=30),
                  st.lists(st.sampled_from(FRAGMENTS), max_size=8).map("".join))


@settings(max_examples=300, deadline=None)
@given(target=NAMES, label=NAMES, metric=NAMES)
def test_random_names_never_add_elements_or_reach_attributes(target: str, label: str,
                                                             metric: str) -> None:
    # the marker keeps a name from matching template text by chance ("a" in "class")
    target, label, metric = "☃" + target, f"cross-cultural ☃{label}", "☃" + metric
    page = render_html(make_doc(target, label, metric), {})
    _assert_safe(page, target, label, metric)


def test_report_command_rewrites_the_report(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "metrics.json").write_text(json.dumps(make_doc()))
    (tmp_path / "report.html").write_text("stale")
    assert main(["report", str(tmp_path)]) == 0
    page = (tmp_path / "report.html").read_text()
    assert page.startswith("<!doctype html>") and "Target: china" in page
    assert str(tmp_path / "report.html") in capsys.readouterr().out


def test_report_command_without_metrics_is_one_line_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no metrics.json" in err and str(tmp_path) in err
    assert not (tmp_path / "report.html").exists()


def test_report_command_on_a_foreign_json_leaves_the_report(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "report.html").write_text("previous")
    for bad in ('["not", "metrics"]', json.dumps({**make_doc(), "aggregates": []}), "{"):
        (tmp_path / "metrics.json").write_text(bad)
        assert main(["report", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "metrics.json" in err, err
        assert (tmp_path / "report.html").read_text() == "previous"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "report.html"]
