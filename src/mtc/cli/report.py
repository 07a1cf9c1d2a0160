"""``mtc-report SWEEP_DIR``: gather every job of a Hydra multirun into the paper's table layout.

Writes SWEEP_DIR/report/ (report.md, report.csv, report.json, curves_<metric>.png) and prints the
table; see :mod:`mtc.report`.
"""

from __future__ import annotations

import argparse
import sys


def parse_arguments(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="mtc-report", description="Gather the jobs of an mtc-train multirun into the paper's table layout: "
        "per setting the best training and all evaluations (mean ± std), the paper's published numbers, "
        "failed jobs, and training curves.")
    parser.add_argument("sweep_dir", help="the multirun folder (outputs/<task>/multiruns/<time>)")
    parser.add_argument("--out", help="where the report goes (default: SWEEP_DIR/report)")
    parser.add_argument("--group-by", action="append", metavar="KEY",
                        help="make rows from these override/config keys only (repeatable; default: every override "
                             "except the ignored ones)")
    parser.add_argument("--ignore-key", action="append", metavar="KEY",
                        help="override keys whose values are repetitions of one setting (repeatable; default: seed)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from ..report import DEFAULT_IGNORED_KEYS, SweepError, make_report

    args = parse_arguments(sys.argv[1:] if argv is None else argv)
    try:
        report = make_report(args.sweep_dir, out=args.out, group_by=args.group_by,
                             ignored_keys=tuple(args.ignore_key) if args.ignore_key else DEFAULT_IGNORED_KEYS)
    except (SweepError, ValueError) as error:
        print(f"mtc-report: error: {error}", file=sys.stderr)
        return 2
    print(f"report written to {report.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
