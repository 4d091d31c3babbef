"""A dependency-free progress display for long jobs (synthesis, building, training, evaluation).

On a terminal it redraws one line (`label  [#####     ]  42/100  12.3 it/s  eta 5s  key=value`);
when stderr is not a terminal (CI logs) it prints a line at most every `log_every` seconds, so the
log shows the job is alive without flooding it. `quiet=True` silences it.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def _fmt_seconds(s: float) -> str:
    if s != s or s == float("inf"):
        return "?"
    s = int(round(s))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    def __init__(
        self,
        total: int | None,
        label: str,
        unit: str = "it",
        quiet: bool = False,
        stream: TextIO | None = None,
        log_every: float = 10.0,
    ):
        self.total = total
        self.label = label
        self.unit = unit
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.log_every = log_every
        self.n = 0
        self.t0 = time.perf_counter()
        self._last_draw = 0.0
        self._postfix = ""

    def update(self, n: int = 1, **postfix: object) -> None:
        self.n += n
        if postfix:
            self._postfix = "  ".join(
                f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in postfix.items()
            )
        now = time.perf_counter()
        interval = 0.1 if self.tty else self.log_every
        finished = self.total is not None and self.n >= self.total
        if now - self._last_draw >= interval and not (finished and not self.tty):  # close() prints the last line
            self._draw(now)

    def _draw(self, now: float, final: bool = False) -> None:
        if self.quiet:
            return
        self._last_draw = now
        elapsed = max(now - self.t0, 1e-9)
        rate = self.n / elapsed
        if self.total:
            frac = min(self.n / self.total, 1.0)
            bar = "#" * int(frac * 24)
            eta = (self.total - self.n) / rate if rate > 0 else float("inf")
            body = f"[{bar:<24}] {self.n}/{self.total}  {rate:.1f} {self.unit}/s  "
            body += f"{'done in ' + _fmt_seconds(elapsed) if final else 'eta ' + _fmt_seconds(eta)}"
        else:
            body = f"{self.n} {self.unit}  {rate:.1f} {self.unit}/s  {_fmt_seconds(elapsed)}"
        line = f"{self.label}  {body}  {self._postfix}".rstrip()
        if self.tty:
            self.stream.write("\r\x1b[2K" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        self._draw(time.perf_counter(), final=True)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
