"""JSON schema of metrics.json (checked by the tests and by ``dlirl experiment``)."""

from __future__ import annotations

from typing import Any

import jsonschema

from dlirl.experiments.schemes import AGENTS_SUFFIX, SCHEMES

_STAT = {
    "type": "object",
    "required": ["mean", "std", "n", "values"],
    "properties": {"mean": {"type": "number"}, "std": {"type": "number", "minimum": 0},
                   "n": {"type": "integer", "minimum": 1},
                   "values": {"type": "array", "items": {"type": "number"}}},
}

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
    "required": ["metrics_version", "dlirl_version", "config", "targets", "runs", "aggregates",
                 "data_dependence_reduction", "crossovers", "culture_vectors"],
    "properties": {
        "metrics_version": {"const": 1},
        "dlirl_version": {"type": "string"},
        "config": {"type": "object"},
        "targets": {"type": "array", "items": {"type": "string"}, "minItems": 1},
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
        "data_dependence_reduction": {
            "type": "object",
            "additionalProperties": {"type": "object", "additionalProperties": {
                "type": "object", "additionalProperties": {
                    "type": "object", "required": ["reached"],
                    "properties": {"reached": {"type": "boolean"},
                                   "fraction": {"type": "number"},
                                   "reduction": {"type": "number"},
                                   "km": {"type": "number"}}}}},
        },
        "crossovers": {"type": "object"},
        "culture_vectors": {"type": "object", "required": ["source", "targets"]},
    },
}


def validate_metrics(doc: dict[str, Any]) -> None:
    """Raise jsonschema.ValidationError unless ``doc`` is a valid metrics.json."""
    jsonschema.validate(doc, METRICS_SCHEMA)
