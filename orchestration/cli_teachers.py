"""``classroom teachers``: list the curriculum algorithms and their hyperparameters."""

from __future__ import annotations

import argparse
import json
from typing import Any

from teacher_service.teachers import TEACHER_NAMES, needs_prior, teacher_hyperparameters

__all__ = ["register"]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "teachers", help="list the teachers and their hyperparameters (paper defaults)"
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    table: dict[str, dict[str, Any]] = {
        name: {"needs_prior": needs_prior(name), "hyperparameters": teacher_hyperparameters(name)}
        for name in TEACHER_NAMES
    }
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    for name, entry in table.items():
        prior = "  (needs a prior)" if entry["needs_prior"] else ""
        print(f"{name}{prior}")
        for key, value in entry["hyperparameters"].items():
            print(f"    {key} = {value!r}")
    return 0
