"""JSON schema of metrics.json (checked by the tests and by ``dlirl experiment``)."""

from __future__ import annotations

from typing import Any

import jsonschema

from dlirl.experiments.schemes import AGENTS_SUFFIX, SCHEMES

_STAT = {
    "type": "object",
    "required": ["mean", "std", "n", "values", "lo", "hi"],
    "properties": {"mean": {"type": "number"}, "std": {"type": "number", "minimum": 0},
                   "n": {"type": "integer", "minimum": 1},
                   "values": {"type": "array", "items": {"type": "number"}},
                   "lo": {"type": "number"}, "hi": {"type": "number"}},
}

_VERDICT = {"enum": ["better", "worse", "indistinguishable", None]}

_NEEDED = {
    "type": ["object", "null"],
    "required": ["fraction", "vehicles", "km"],
    "properties": {"fraction": {"type": "number"}, "vehicles": {"type": "number"},
                   "km": {"type": "number"}},
}

_REDUCTION = {
    "type": "object",
    "required": ["reached", "fraction", "percent", "vehicles", "km", "localized_needed",
                 "margin", "note"],
    "properties": {"reached": {"type": "boolean"},
                   "fraction": {"type": ["number", "null"]},
                   "percent": {"type": ["number", "null"]},
                   "vehicles": {"type": ["number", "null"]},
                   "km": {"type": ["number", "null"]},
                   "localized_needed": _NEEDED,
                   "margin": {"type": "number", "minimum": 0},
                   "note": {"type": "string"}},
}

#: Keys that must never appear in metrics.json: timings differ between identical runs.
TIMING_KEYS = ("wall_s", "ego_steps_per_s", "km_per_s")

_AMOUNT = {
    "type": "object",
    "required": ["fraction", "vehicles", "km", "samples"],
    "properties": {"fraction": {"type": ["number", "null"]},
                   "vehicles": {"type": "number", "minimum": 0},
                   "km": {"type": "number", "minimum": 0},
                   "samples": {"type": "number", "minimum": 0}},
}

METRICS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "dlirl experiment metrics",
    "type": "object",
    "required": ["metrics_version", "dlirl_version", "config", "targets", "headline_metrics",
                 "metric_info", "runs", "aggregates", "verdicts", "applicable_metrics",
                 "data_dependence_reduction", "findings", "culture_vectors"],
    "properties": {
        "metrics_version": {"const": 2},
        "dlirl_version": {"type": "string"},
        "config": {"type": "object"},
        "targets": {"type": "array", "items": {"type": "string"}, "minItems": 1},
        "headline_metrics": {"type": "array", "items": {"type": "string"}, "minItems": 1},
        "metric_info": {
            "type": "object",
            "additionalProperties": {
                "type": "object", "required": ["unit", "lower_is_better", "kind", "description"],
                "properties": {"unit": {"type": "string"},
                               "lower_is_better": {"type": "boolean"},
                               "kind": {"enum": ["distance", "rate", "signed", "realism",
                                                 "diagnostic"]},
                               "description": {"type": "string"}}},
        },
        "runs": {
            "type": "array", "minItems": 1,
            "items": {
                "type": "object",
                "required": ["key", "run", "label", "amount", "metrics"],
                "properties": {
                    "key": {"type": "string"},
                    "label": {"type": "string"},
                    "run": {"type": "object",
                            "required": ["target", "scheme", "fraction", "vehicles", "seed"],
                            "properties": {
                                "scheme": {"enum": list(SCHEMES)},
                                "agents": {"enum": list(AGENTS_SUFFIX)},
                                "seed": {"type": "integer"}}},
                    "amount": _AMOUNT,
                    "metrics": {"type": "object", "minProperties": 1,
                                "additionalProperties": {"type": "number"}},
                },
            },
        },
        "aggregates": {
            "type": "object",
            "additionalProperties": {  # target
                "type": "object",
                "additionalProperties": {  # scheme label
                    "type": "object",
                    "additionalProperties": {  # amount
                        "type": "object",
                        "required": ["fraction", "vehicles", "km", "samples", "seeds", "metrics"],
                        "properties": {"metrics": {"type": "object",
                                                   "additionalProperties": _STAT}},
                    },
                },
            },
        },
        "verdicts": {  # target -> label -> amount -> metric -> reference -> verdict
            "type": "object",
            "additionalProperties": {"type": "object", "additionalProperties": {
                "type": "object", "additionalProperties": {
                    "type": "object", "additionalProperties": {
                        "type": "object",
                        "required": ["vs_direct", "vs_idm", "vs_localized_full"],
                        "properties": {"vs_direct": _VERDICT, "vs_idm": _VERDICT,
                                       "vs_localized_full": _VERDICT}}}}},
        },
        "applicable_metrics": {"type": "object", "additionalProperties": {
            "type": "array", "items": {"type": "string"}}},
        "data_dependence_reduction": {  # target -> cumulant mode -> metric
            "type": "object",
            "additionalProperties": {"type": "object", "additionalProperties": {
                "type": "object", "additionalProperties": _REDUCTION}},
        },
        "findings": {"type": "object", "additionalProperties": {
            "type": "array", "items": {"type": "string"}}},
        "culture_vectors": {"type": "object", "required": ["source", "targets"]},
    },
}


def _timing_paths(obj: Any, path: str = "") -> list[str]:
    if isinstance(obj, dict):
        return [p for k, v in obj.items()
                for p in ([f"{path}{k}"] if k in TIMING_KEYS else [])
                + _timing_paths(v, f"{path}{k}.")]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in _timing_paths(v, f"{path}{i}.")]
    return []


def validate_metrics(doc: dict[str, Any]) -> None:
    """Raise jsonschema.ValidationError unless ``doc`` is a valid metrics.json: the schema,
    every headline metric described in metric_info, and no timing anywhere."""
    jsonschema.validate(doc, METRICS_SCHEMA)
    missing = [m for m in doc["headline_metrics"] if m not in doc["metric_info"]]
    if missing:
        raise jsonschema.ValidationError(f"headline metrics without metric_info: {missing}")
    timing = _timing_paths(doc)
    if timing:
        raise jsonschema.ValidationError(f"timing fields in metrics.json: {timing[:3]}")
