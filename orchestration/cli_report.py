"""``classroom report``: the paper's Table 1 and figures from experiment folders.

    classroom report results/toy-paper                      # markdown table, report.md
    classroom report results/paper-default results/paper-short --format latex
    classroom report results/toy-paper --format csv --plots figs/ --seed 3

Writes ``report.md`` (with relative links to the PNG figures) into the first folder,
the figures into ``--plots`` (default: ``FIRST_FOLDER/figures``), and prints the table.
A partial experiment reports its finished runs and lists the missing ones.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["register", "report_after_run"]


def register(subparsers: Any) -> None:
    from orchestration.report import FORMATS

    parser = subparsers.add_parser(
        "report",
        help="Table 1 (mean ± std, Welch's t-test vs ALP-GMM) and figures of experiment folders",
        description="\n\n".join(__doc__.split("\n\n")[1:]) if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "folders", nargs="+", type=Path, metavar="RUN_DIR", help="experiment folder(s)"
    )
    parser.add_argument("--format", choices=FORMATS, default="md", help="table format (stdout)")
    parser.add_argument("--plots", type=Path, help="figure folder (default: RUN_DIR/figures)")
    parser.add_argument(
        "--seed", type=int, help="seed whose curriculum is drawn (default: first finished)"
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from orchestration.report import write_report
    from teacher_service.threads import limit_threads

    limit_threads(1, include_torch=False)
    result = write_report(list(args.folders), args.format, args.plots, args.seed)
    print(result.text, end="" if result.text.endswith("\n") else "\n")
    for name, missing in result.missing.items():
        count = sum(len(v) for v in missing.values())
        if count:
            print(f"{name}: partial, {count} runs have not finished (see report)", file=sys.stderr)
    print(f"report: {result.report_md} ({len(result.figures)} figures)", file=sys.stderr)
    return 0


def report_after_run(out: Path) -> None:
    """The end of ``classroom run``: write the report; a failure here only warns."""
    from orchestration.report import write_report

    try:
        result = write_report([out])
    except Exception as error:  # the results are on disk; the report can be rerun
        print(
            f"report not written ({type(error).__name__}: {error}); run `classroom report "
            f"{out}` to retry",
            file=sys.stderr,
        )
        return
    print(f"report: {result.report_md} ({len(result.figures)} figures)", file=sys.stderr)
