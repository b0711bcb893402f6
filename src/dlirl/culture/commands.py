"""Command-line commands of this subpackage (registered by dlirl.cli)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add this subpackage's commands to ``sub``. (Filled in by the subpackage's issue.)"""
