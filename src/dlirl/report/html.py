"""The experiment report: one self-contained HTML page (figures embedded as PNG) that says
what happened. Per target: the verdict table (headline metrics x schemes at each amount, mean
and interval, marked better / worse / not distinguishable against direct deployment, the
calibrated IDM at the same amount and the localized LSTM with 100 % of the data), the
data-dependence reduction in plain sentences, the findings, then the figures.

Rendered from metrics.json (docs/experiments.md) with the Jinja2 template
``templates/report.html.j2`` (autoescaped): no string from the data reaches the page
unescaped, and no id or attribute is built from one."""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jinja2
from matplotlib.figure import Figure

from dlirl.errors import DataFormatError, DlirlError
from dlirl.experiments.metric_registry import DEFAULT_HEADLINE
from dlirl.experiments.runner import RunSpec
from dlirl.experiments.schemes import SCHEMES
from dlirl.experiments.workspace import Workspace
from dlirl.io import atomic_file, read_json
from dlirl.report import figures as F

if TYPE_CHECKING:
    from dlirl.experiments.config import ExperimentConfig
    from dlirl.experiments.runner import Context

#: Figure ids, in page order; the tests check the report for every one.
FIGURES = ("sample_case", "densities", "lane_change", "styles", "ttc", "data_efficiency",
           "culture_vectors")

#: Per-target figures: id, title, caption.
TARGET_FIGURES = (
    ("sample_case", "Sample case",
     "paths of the original, cross-cultural and localized drives of one test vehicle, with TTC "
     "ahead, ax and ay"),
    ("densities", "Behaviour distributions",
     "ax, ay, vx, vy densities of the logs and of the rollouts"),
    ("lane_change", "Lane-change frequency",
     "per scheme and fraction over seeds; dashed: the logs"),
    ("styles", "Driving styles",
     "per-vehicle speed and acceleration, three equal groups, centroids"),
    ("ttc", "TTC densities", "TTC per direction, logs and rollouts"),
    ("data_efficiency", "Data efficiency",
     "the headline metrics against the kilometres of target data: mean and interval band per "
     "scheme (the logged traffic where the experiment also ran reactive followers); dotted: "
     "schemes without target data"),
)
CULTURE_VECTORS = ("culture_vectors", "Culture vectors w",
                   "the archetype's w (source) and each target's recalibrated w")

#: Verdict columns: key in metrics.json, letter on the page, what it compares with.
VERDICT_KEYS = (("vs_direct", "D", "direct deployment"),
                ("vs_idm", "I", "the calibrated IDM at the same amount"),
                ("vs_localized_full", "L", "the localized LSTM with 100 % of the data"))
VERDICT_MARKS = {"better": "+", "worse": "−", "indistinguishable": "≈"}


def scheme_label(name: str, cumulants: str | None = None, agents: str = "log") -> str:
    """The label the scheme registry gives the runs of scheme ``name`` (metrics.json keys its
    aggregates by label)."""
    return RunSpec("", name, cumulants, None, None, None, 0, agents).label


def _label_start(name: str) -> str:
    """What every label of scheme ``name`` starts with, whatever its cumulants and mode."""
    hole = "\0"
    return RunSpec("", name, hole, hole, None, None, 0).label.split(hole)[0]


#: Scheme rows in the registry's order (matched by the start of their labels), then any
#: others by name.
SCHEME_ORDER = tuple(_label_start(name) for name in SCHEMES)
AGENTS_TITLES = {"log": "Other traffic replayed from the logs",
                 "idm": "Reactive IDM followers around the ego"}

_TEMPLATE = "report.html.j2"


@dataclass(frozen=True)
class Drawn:
    """A figure as the page shows it: a base64 PNG, or the reason it is not available."""

    png: str | None
    note: str


# ------------------------------------------------------------------------ entry points
def write_report(out: Path, cfg: ExperimentConfig, ctx: Context,
                 metrics: dict[str, Any]) -> Path:
    """Write OUT/report.html (self-contained) at the end of an experiment; return its path.
    Everything shown comes from ``metrics`` (its ``config`` too) and the experiment folder;
    ``ctx`` adds where the targets' datasets are (the sample case's logs)."""
    return _write(metrics, F.Sources(Workspace(Path(out)), dict(ctx.cultures)))


def render_report(out: Path) -> Path:
    """Re-render OUT/report.html from OUT/metrics.json and the run folders; return its path."""
    ws = Workspace(Path(out))
    path = ws.metrics
    if not path.is_file():
        raise DlirlError(f"{out}: no metrics.json (not a finished experiment folder)")
    doc = read_json(path, what="metrics.json")
    if not isinstance(doc, dict) or not isinstance(doc.get("targets"), list):
        raise DataFormatError("not a metrics.json: no 'targets' list", file=path)
    try:
        return _write(doc, F.Sources(ws))
    except (KeyError, TypeError, AttributeError) as exc:
        raise DataFormatError(f"unexpected content ({type(exc).__name__}: {exc})",
                              file=path) from None


def _write(metrics: dict[str, Any], src: F.Sources) -> Path:
    page = render_html(metrics, draw_figures(metrics, src))
    path = src.ws.report
    with atomic_file(path) as fh:
        fh.write(page)
    return path


# ----------------------------------------------------------------------------- figures
def figure_id(fid: str, target_index: int | None = None) -> str:
    """The HTML id of a figure: from its fixed id and the target's index, never its name."""
    return f"fig-{fid}" if target_index is None else f"fig-{fid}-{target_index}"


def draw_figures(metrics: dict[str, Any], src: F.Sources) -> dict[str, Drawn]:
    """Every figure of the report by its HTML id; those whose inputs are missing say why."""
    by_target: dict[str, list[dict[str, Any]]] = {}
    for r in metrics.get("runs", []):
        by_target.setdefault(r["run"]["target"], []).append(r)
    makers: dict[str, F.FigureMaker] = {
        "sample_case": F.fig_sample_case, "densities": F.fig_densities,
        "lane_change": F.fig_lane_change, "styles": F.fig_styles, "ttc": F.fig_ttc}
    out: dict[str, Drawn] = {}
    for i, target in enumerate(metrics["targets"]):
        makers["data_efficiency"] = F.fig_data_efficiency(table_metrics(metrics, target))
        args = (src, metrics, target, by_target.get(target, []))
        for fid, _, caption in TARGET_FIGURES:
            out[figure_id(fid, i)] = _draw(makers[fid], args, caption)
    out[figure_id(CULTURE_VECTORS[0])] = _draw(F.fig_culture_vectors, (metrics,),
                                               CULTURE_VECTORS[2])
    return out


def _draw(make: Callable[..., Figure], args: tuple[Any, ...], caption: str) -> Drawn:
    try:
        return Drawn(F.png(make(*args)), caption)
    except Exception as exc:
        # A missing piece, an older metrics.json, text matplotlib cannot lay out: the page
        # says so; one figure never costs the report written at the end of an experiment.
        F.plt.close("all")
        reason = str(exc) if isinstance(exc, F.Missing | DlirlError | OSError) else \
            f"{type(exc).__name__}: {exc}"
        return Drawn(None, f"{caption} ({reason})")


# ------------------------------------------------------------------------------ tables
def table_metrics(metrics: dict[str, Any], target: str) -> list[str]:
    """The metrics of a target's verdict table and data-efficiency figure: the applicable
    headline metrics (all headline metrics that have a value where metrics.json does not say)."""
    applicable = metrics.get("applicable_metrics", {}).get(target)
    if applicable is not None:
        return [str(m) for m in applicable]
    agg = metrics.get("aggregates", {}).get(target, {})
    present = {m for by in agg.values() for v in by.values()
               for m, s in v.get("metrics", {}).items() if s and s.get("mean") is not None}
    headline = metrics.get("headline_metrics") or DEFAULT_HEADLINE
    return [m for m in headline if m in present]


def _scheme_rank(label: str) -> tuple[int, str]:
    base, _ = F.split_label(label)
    rank = next((i for i, p in enumerate(SCHEME_ORDER) if base.startswith(p)), len(SCHEME_ORDER))
    return rank, base


def _amount_rank(key: str, entry: Mapping[str, Any]) -> tuple[int, float]:
    if entry.get("fraction") is not None:
        return 1, float(entry["fraction"])
    m = re.fullmatch(r"n=(\d+)", key)
    return (2, float(m.group(1))) if m else (0, 0.0)


def amount_text(key: str, entry: Mapping[str, Any]) -> str:
    """'1.33 %', '5 vehicles' or 'no target data'."""
    if entry.get("fraction") is not None:
        return f"{100 * float(entry['fraction']):.3g} %"
    m = re.fullmatch(r"n=(\d+)", key)
    return f"{m.group(1)} vehicles" if m else "no target data"


def num(v: Any, digits: int = 4) -> str:
    return "n/a" if v is None else f"{float(v):.{digits}g}"


def _references(by_label: Mapping[str, Any], label: str, akey: str
                ) -> dict[str, Mapping[str, Any] | None]:
    """The amount entries each verdict compares with (None where the experiment has none)."""
    base, agents = F.split_label(label)
    mode = re.search(r"\(([^()]*)\)$", base)  # the cumulant mode, as the labels show it
    direct = by_label.get(scheme_label("direct", mode.group(1), agents)) if mode else None
    if direct is None:  # schemes without a cumulant mode: the first direct deployment
        direct = next((by_label[lab] for lab in sorted(by_label)
                       if lab.startswith(_label_start("direct"))
                       and F.split_label(lab)[1] == agents), None)
    return {"vs_direct": (direct or {}).get("none"),
            "vs_idm": by_label.get(scheme_label("idm", agents=agents), {}).get(akey),
            "vs_localized_full": by_label.get(scheme_label("localized", agents=agents),
                                              {}).get("f=1")}


def judge(stated: str | None, cand: Mapping[str, Any] | None,
          ref: Mapping[str, Any] | None) -> str | None:
    """The verdict shown for a candidate stat against a reference stat: metrics.json's own,
    except that equal values are never better or worse."""
    if stated in ("better", "worse") and cand is not None and ref is not None \
            and cand.get("mean") is not None and cand.get("mean") == ref.get("mean"):
        return "indistinguishable"
    return stated


def verdict_tables(metrics: dict[str, Any], target: str) -> list[dict[str, Any]]:
    """One table per agents setting: rows = scheme x amount, cells = the table metrics."""
    names = table_metrics(metrics, target)
    agg = metrics.get("aggregates", {}).get(target, {})
    verdicts = metrics.get("verdicts", {}).get(target, {})
    tables: dict[str, dict[str, Any]] = {}
    for label in sorted(agg, key=_scheme_rank):
        base, agents = F.split_label(label)
        table = tables.setdefault(agents, {"title": AGENTS_TITLES.get(agents, agents),
                                           "rows": []})
        by_amount = agg[label]
        for akey in sorted(by_amount, key=lambda k: _amount_rank(k, by_amount[k])):
            entry = by_amount[akey]
            refs = _references(agg, label, akey)
            cells: list[dict[str, Any]] = []
            for m in names:
                stat = entry.get("metrics", {}).get(m)
                if stat is None or stat.get("mean") is None:
                    cells.append({"mean": "n/a", "interval": "", "marks": []})
                    continue
                lo, hi = F.interval(stat)
                stated = verdicts.get(label, {}).get(akey, {}).get(m, {})
                marks: list[dict[str, str]] = []
                for key, letter, _ in VERDICT_KEYS:
                    ref = refs[key]
                    v = judge(stated.get(key), stat,
                              None if ref is None else ref.get("metrics", {}).get(m))
                    if v in VERDICT_MARKS:
                        marks.append({"cls": v, "text": f"{VERDICT_MARKS[v]}{letter}"})
                cells.append({"mean": num(stat["mean"]),
                              "interval": f"[{num(lo, 3)}, {num(hi, 3)}]", "marks": marks})
            table["rows"].append({
                "scheme": base, "amount": amount_text(akey, entry),
                "vehicles": num(entry.get("vehicles"), 3), "km": num(entry.get("km"), 3),
                "cells": cells})
    return [tables[a] for a in sorted(tables, key=lambda a: (a != "log", a))]


def metric_legend(metrics: dict[str, Any], names: list[str]) -> list[dict[str, str]]:
    info = metrics.get("metric_info", {})
    out = []
    for m in names:
        i = info.get(m, {})
        better = "lower is better" if i.get("lower_is_better", True) else "higher is better"
        unit = f" ({i['unit']})" if i.get("unit") else ""
        text = "; ".join(t for t in (f"{i.get('description', '')}{unit}".strip(), better) if t)
        out.append({"name": m, "text": text})
    return out


# -------------------------------------------------------------------------------- text
def reduction_sentences(metrics: dict[str, Any], target: str) -> list[str]:
    """Per cumulant mode and table metric: where cross-cultural deployment reaches the
    localized LSTM with 100 % of the data (within the margin), or plainly that it does not."""
    ddr = metrics.get("data_dependence_reduction", {}).get(target, {})
    names = table_metrics(metrics, target)
    out = []
    for mode, per_metric in ddr.items():
        for m in [m for m in names if m in per_metric]:
            v = per_metric[m]
            margin = v.get("margin")
            tol = "its seed spread" if margin is None else f"{100 * float(margin):.3g} %"
            who = f"Cross-cultural deployment ({mode})"
            if not v.get("reached"):
                s = (f"{m}: not reached. {who} does not come within {tol} of the localized "
                     "LSTM with 100 % of the data at any tested amount.")
            else:
                percent = v.get("percent")
                if percent is None and v.get("reduction") is not None:
                    percent = 100 * float(v["reduction"])
                s = (f"{m}: reached. {who} comes within {tol} of the localized LSTM with 100 % "
                     f"of the data from {_amount(v)} of the target data")
                s += "." if percent is None else f": a data-dependence reduction of {num(percent, 3)} %."
                need = v.get("localized_needed")
                if need:
                    s += f" The localized LSTM needs {_amount(need)} for the same."
            if v.get("note"):
                s += f" {v['note']}"
            out.append(s)
    return out


def _amount(v: Mapping[str, Any]) -> str:
    parts = []
    if v.get("fraction") is not None:
        parts.append(f"{100 * float(v['fraction']):.3g} %")
    extra = []
    if v.get("vehicles") is not None:
        extra.append(f"{float(v['vehicles']):.0f} vehicles")
    if v.get("km") is not None:
        extra.append(f"{float(v['km']):.2f} km")
    if extra:
        parts.append(f"({', '.join(extra)})")
    return " ".join(parts) or "an unknown amount"


# -------------------------------------------------------------------------------- page
@functools.cache
def _environment() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.PackageLoader("dlirl.report", "templates"),
                              autoescape=True, undefined=jinja2.StrictUndefined,
                              trim_blocks=True, lstrip_blocks=True)


def page_context(metrics: dict[str, Any], drawn: Mapping[str, Drawn]) -> dict[str, Any]:
    """Everything the template shows, as plain strings and lists (escaped by the template)."""

    def figure(fid: str, title: str, caption: str, index: int | None = None) -> dict[str, Any]:
        hid = figure_id(fid, index)
        d = drawn.get(hid, Drawn(None, f"{caption} (not drawn)"))
        return {"id": hid, "title": title, "png": d.png, "note": d.note}

    cfg = metrics.get("config", {})
    targets = []
    for i, target in enumerate(metrics["targets"]):
        names = table_metrics(metrics, target)
        targets.append({
            "index": i, "name": str(target), "metrics": names,
            "tables": verdict_tables(metrics, target),
            "legend": metric_legend(metrics, names),
            "reductions": reduction_sentences(metrics, target),
            "findings": [str(s) for s in metrics.get("findings", {}).get(target, [])],
            "figures": [figure(fid, title, cap, i) for fid, title, cap in TARGET_FIGURES]})
    return {
        "name": str(cfg.get("name", "")),
        "source": str(cfg.get("source", {}).get("name", "")),
        "seeds": ", ".join(str(s) for s in cfg.get("seeds", [])),
        "n_runs": len(metrics.get("runs", [])),
        "targets": targets,
        "verdict_keys": [{"letter": letter, "what": what} for _, letter, what in VERDICT_KEYS],
        "culture_vectors": figure(*CULTURE_VECTORS),
    }


def render_html(metrics: dict[str, Any], drawn: Mapping[str, Drawn]) -> str:
    """The report page for ``metrics`` with the figures ``drawn`` (by HTML id)."""
    return _environment().get_template(_TEMPLATE).render(page_context(metrics, drawn))
