"""What every `sddt` command shares: option types, output, logging, the error paths."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import sys
import tempfile
import traceback
from pathlib import Path

from toolchain.errors import EXIT_INTERNAL


DEFAULT_DATA = Path("data/default")


def _positive(kind):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be positive")
        return v
    parse.__name__ = kind.__name__
    return parse


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be in [0, 1)")
    return v


def device(text: str) -> str:
    """--device: cpu, cuda or cuda:N, and CUDA only where this torch has a GPU (else one line, exit 2)."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a device (cpu, cuda or cuda:N)")
    if text.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"{text}: no CUDA device here (torch {torch.__version__}); use --device cpu")
    return text


def _emit(args, obj: dict, human: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False))
    elif human:
        print(human)


def _json_default(o):
    return None


def common(q: argparse.ArgumentParser) -> None:
    q.add_argument("--json", action="store_true", help="print one machine-readable JSON object on stdout")
    q.add_argument("--quiet", action="store_true", help="no progress display")
    q.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="diagnostics on stderr (engine choices, cache hits and misses, resolved files), beside the progress")


LOGGERS = ("toolchain", "teacher", "student", "quant")


def setup_logging(verbose: bool) -> None:
    """Diagnostics through `logging` (each module's logger, under the four packages), on stderr:
    warnings always, debug records with --verbose (or SDDT_VERBOSE=1, which torchrun workers inherit)."""
    import logging

    verbose = verbose or os.environ.get("SDDT_VERBOSE", "") not in ("", "0")
    if verbose:
        os.environ["SDDT_VERBOSE"] = "1"          # the processes a command starts (torchrun workers) log too
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("sddt %(levelname)s %(name)s: %(message)s"))
    for name in LOGGERS:
        log = logging.getLogger(name)
        log.handlers[:] = [handler]
        log.propagate = False
        log.setLevel(logging.DEBUG if verbose else logging.WARNING)


def _internal_error(exc: BaseException) -> int:
    log_dir = Path(os.environ.get("SDDT_LOG_DIR", Path(tempfile.gettempdir()) / "sddt-logs"))
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"error-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    path.write_text("".join(traceback.format_exception(exc)))
    print(f"sddt: internal error: {type(exc).__name__}: {exc} (traceback in {path})", file=sys.stderr)
    return EXIT_INTERNAL


def _error_file(line: str) -> None:
    """Under a launcher that hides exit codes (torchrun exits 1 for any failed worker), the one line
    of bad input also goes to $SDDT_ERROR_FILE, where the parent (the pipeline) reads it."""
    path = os.environ.get("SDDT_ERROR_FILE")
    if path:
        try:
            with open(path, "a") as f:
                f.write(line + "\n")
        except OSError:
            pass
