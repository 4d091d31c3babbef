"""The source tree's git commit, the one definition every record the toolchain writes uses
(pipeline.json, quant.json, the deployable's manifest)."""

from __future__ import annotations

import subprocess
from pathlib import Path

DIRTY_SUFFIX = "-dirty"   # as `git describe --dirty` marks a work tree with uncommitted changes to tracked files
_ROOT = Path(__file__).resolve().parent.parent


def git_commit(root: str | Path = _ROOT) -> str | None:
    """HEAD of the source tree at `root`, with DIRTY_SUFFIX when tracked files have uncommitted
    changes; None when it is not a git checkout (an installed wheel) or git is unavailable."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + (DIRTY_SUFFIX if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None
