"""``classroom report``: the paper's Table 1 and figures from experiment folders.

    classroom report results/toy-paper                      # markdown table, report.md
    classroom report results/paper-default results/paper-short --format latex
    classroom report results/toy-paper --format csv --plots figs/ --seed 3
    classroom report s3://my-bucket/studies/toy-paper         # straight from storage

Writes ``report.md`` (with relative links to the PNG figures) into the first folder,
the figures into ``--plots`` (default: ``FIRST_FOLDER/figures``), and prints the table.
A partial experiment reports its finished runs and lists the missing ones. A storage URI
(``classroom run --storage``) is read through a local copy, and the report and its
figures are uploaded next to the experiment.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from orchestration.layout import ExperimentFolder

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
        "folders", nargs="+", metavar="RUN_DIR", help="experiment folder(s) or storage URI(s)"
    )
    parser.add_argument("--format", choices=FORMATS, default="md", help="table format (stdout)")
    parser.add_argument("--plots", type=Path, help="figure folder (default: RUN_DIR/figures)")
    parser.add_argument(
        "--seed", type=int, help="seed whose curriculum is drawn (default: first finished)"
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from orchestration.layout import open_experiment
    from teacher_service.threads import limit_threads

    limit_threads(1, include_torch=False)
    folders = [open_experiment(f) for f in args.folders]
    result = _write_report(folders, args.format, args.plots, args.seed)
    print(result.text, end="" if result.text.endswith("\n") else "\n")
    for name, missing in result.missing.items():
        count = sum(len(v) for v in missing.values())
        if count:
            print(f"{name}: partial, {count} runs have not finished (see report)", file=sys.stderr)
    _print_written(result, folders[0])
    return 0


def _write_report(
    folders: list[ExperimentFolder], fmt: str = "md", plots: Any = None, seed: int | None = None
) -> Any:
    """The report of ``folders`` (local copies), uploaded to the first one's storage."""
    from orchestration.report import write_report

    result = write_report([f.path for f in folders], fmt, plots, seed)
    home = folders[0]
    for path in (result.report_md, *result.figures):
        if path.resolve().is_relative_to(home.path.resolve()):
            home.upload(path)
    return result


def _print_written(result: Any, home: ExperimentFolder) -> None:
    where = f" and {home.location}/{result.report_md.name}" if home.storage else ""
    print(f"report: {result.report_md}{where} ({len(result.figures)} figures)", file=sys.stderr)


def report_after_run(out: ExperimentFolder | Path) -> None:
    """The end of ``classroom run``: write the report; a failure here only warns."""
    from orchestration.layout import ExperimentFolder

    if not isinstance(out, ExperimentFolder):
        out = ExperimentFolder(out)
    try:
        result = _write_report([out])
    except Exception as error:  # the results are on disk; the report can be rerun
        print(
            f"report not written ({type(error).__name__}: {error}); run `classroom report "
            f"{out.location}` to retry",
            file=sys.stderr,
        )
        return
    _print_written(result, out)
