"""`sddt`: the command line of the toolchain.

Exit codes (the whole CLI): 0 success; 1 a gate failed; 2 bad input or usage (one line naming the
file and the problem, no traceback); 3 an internal error (one line with the path of a log holding
the traceback).
"""

from __future__ import annotations

import argparse
import sys

from toolchain import __version__
from toolchain.errors import EXIT_BAD_INPUT, InputError
from toolchain.cli import data, deploy, planning, release, train
from toolchain.cli.common import _error_file, _internal_error, setup_logging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sddt", description="Distil, quantize, validate and gate the SDD diffusion trajectory planner.")
    p.add_argument("--version", action="version", version=f"sddt {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="diagnostics on stderr (also after the command)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    data.add_parser(sub)
    train._add_train_teacher(sub)
    train._add_distill(sub)
    deploy._add_quantize(sub)
    release._add_validate(sub)
    planning._add_plan(sub)
    planning._add_viz(sub)
    planning._add_evaluate(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(bool(getattr(args, "verbose", False)))
    try:
        return int(args.func(args))
    except InputError as e:
        print(f"sddt: error: {e.line()}", file=sys.stderr)
        _error_file(e.line())
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("sddt: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # the one place that turns any other failure into exit 3 with a log
        return _internal_error(e)

