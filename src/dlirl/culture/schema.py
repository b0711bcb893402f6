"""JSON schemas of the culture profile and of a comparison (documented in docs/profile.md)."""

from __future__ import annotations

from typing import Any

import jsonschema

from dlirl.errors import DataFormatError

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}

DENSITY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["lo", "hi", "width", "n", "density", "below", "above", "mean", "std"],
    "properties": {
        "lo": _NUM, "hi": _NUM, "width": {"type": "number", "exclusiveMinimum": 0},
        "n": {"type": "integer", "minimum": 0},
        "density": {"type": "array", "items": {"type": "number", "minimum": 0}},
        "below": {"type": "number", "minimum": 0, "maximum": 1},
        "above": {"type": "number", "minimum": 0, "maximum": 1},
        "mean": _NUM_OR_NULL, "std": _NUM_OR_NULL,
        "present_share": {"type": "number", "minimum": 0, "maximum": 1},
        "not_closing_share": {"type": "number", "minimum": 0, "maximum": 1},
    },
}

_DIRECTIONS = ("front", "back", "left_front", "left_alongside", "left_back", "right_front",
               "right_alongside", "right_back")
_STYLES = ("conservative", "moderate", "aggressive")

PROFILE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "dlirl culture profile",
    "type": "object",
    "required": ["profile_version", "label", "source_format", "rate_hz", "n_rows", "n_vehicles",
                 "densities", "lane_change", "styles", "ttc", "ttc_avg", "ttc_paper",
                 "ttc_source", "time_headway", "lane_share", "safety"],
    "properties": {
        "profile_version": {"const": 1},
        "label": {"type": "string"},
        "source_format": {"type": "string"},
        "rate_hz": _NUM_OR_NULL,
        "n_rows": {"type": "integer", "minimum": 0},
        "n_vehicles": {"type": "integer", "minimum": 0},
        "densities": {"type": "object", "required": ["ax", "ay", "vx", "vy"],
                      "additionalProperties": DENSITY_SCHEMA},
        "lane_change": {"type": "object", "required": ["frequency", "per_vehicle"],
                        "properties": {"frequency": {"type": "number", "minimum": 0,
                                                     "maximum": 1},
                                       "per_vehicle": {"type": "number", "minimum": 0}}},
        "styles": {
            "type": "object",
            "required": ["sigma_v", "sigma_a", "thresholds", "centroids", "points"],
            "properties": {
                "sigma_v": _NUM, "sigma_a": _NUM,
                "thresholds": {"type": "array", "items": _NUM_OR_NULL, "minItems": 2,
                               "maxItems": 2},
                "centroids": {"type": "object", "required": list(_STYLES),
                              "additionalProperties": {
                                  "type": "object", "required": ["v", "a", "n"],
                                  "properties": {"v": _NUM_OR_NULL, "a": _NUM_OR_NULL,
                                                 "n": {"type": "integer", "minimum": 0}}}},
                "points": {"type": "object", "required": ["v", "a", "group"],
                           "properties": {"v": {"type": "array", "items": _NUM},
                                          "a": {"type": "array", "items": _NUM},
                                          "group": {"type": "array",
                                                    "items": {"enum": [0, 1, 2]}}}},
            },
        },
        "ttc": {"type": "object", "required": list(_DIRECTIONS),
                "additionalProperties": DENSITY_SCHEMA},
        "ttc_avg": DENSITY_SCHEMA,
        "ttc_paper": {"oneOf": [DENSITY_SCHEMA, {"type": "null"}]},
        "ttc_source": {"enum": ["columns", "frames"]},
        "time_headway": DENSITY_SCHEMA,
        "lane_share": {"type": "object", "additionalProperties": {"type": "number",
                                                                  "minimum": 0, "maximum": 1}},
        "safety": {"type": ["object", "null"], "additionalProperties": _NUM},
        "extra": {"type": "object"},
    },
}

_QUANTITIES = {"type": "object", "required": ["ax", "ay", "vx", "vy"],
               "additionalProperties": _NUM_OR_NULL}

COMPARISON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "dlirl profile comparison (every number: 0 = identical, larger = further apart)",
    "type": "object",
    "required": ["comparison_version", "a", "b", "density_mse", "wasserstein", "lane_change",
                 "styles", "ttc", "time_headway", "lane_share"],
    "properties": {
        "comparison_version": {"const": 1},
        "a": {"type": "string"}, "b": {"type": "string"},
        "density_mse": _QUANTITIES,
        "wasserstein": {"type": "object",
                        "required": ["ax", "ay", "vx", "vy", "ttc_avg", "time_headway"],
                        "additionalProperties": _NUM_OR_NULL},
        "lane_change": {"type": "object", "required": ["abs_diff"],
                        "properties": {"abs_diff": _NUM}},
        "styles": {"type": "object", "required": ["centroid_abs_diff", "rmse"],
                   "properties": {
                       "centroid_abs_diff": {
                           "type": "object", "required": list(_STYLES),
                           "additionalProperties": {
                               "type": "object", "required": ["v", "a"],
                               "properties": {"v": _NUM_OR_NULL, "a": _NUM_OR_NULL}}},
                       "rmse": {"type": "object", "required": ["v", "a"],
                                "properties": {"v": _NUM_OR_NULL, "a": _NUM_OR_NULL}}}},
        "ttc": {"type": "object",
                "required": ["rmse", "rmse_by_direction", "avg_rmse", "avg_mean_abs_diff",
                             "paper_wasserstein"],
                "properties": {"rmse": _NUM,
                               "rmse_by_direction": {"type": "object",
                                                     "required": list(_DIRECTIONS),
                                                     "additionalProperties": _NUM},
                               "avg_rmse": _NUM, "avg_mean_abs_diff": _NUM_OR_NULL,
                               "paper_wasserstein": _NUM_OR_NULL}},
        "time_headway": {"type": "object", "required": ["density_mse", "wasserstein"],
                         "properties": {"density_mse": _NUM, "wasserstein": _NUM_OR_NULL}},
        "lane_share": {"type": "object", "required": ["total_variation"],
                       "properties": {"total_variation": {"type": "number", "minimum": 0,
                                                          "maximum": 1}}},
        "safety": {"type": ["object", "null"], "additionalProperties": _NUM},
    },
}


def check(doc: Any, schema: dict[str, Any], *, what: str, file: object = None) -> None:
    """Raise DataFormatError naming the first violation of ``schema`` in ``doc``."""
    try:
        jsonschema.validate(doc, schema)
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "(top level)"
        raise DataFormatError(f"not a valid {what}: at {where}: {exc.message}",
                              file=file) from None
