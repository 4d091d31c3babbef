"""One git_commit() for every record (pipeline.json, quant.json, the deployable manifest), with one
dirty marker; there used to be two helpers marking a dirty tree "-dirty" and "+dirty"."""

import shutil
import subprocess

import pytest

from toolchain.gitrev import DIRTY_SUFFIX, git_commit


def test_every_record_uses_the_one_helper():
    import quant.artifact
    import toolchain.pipeline.run

    assert toolchain.pipeline.run.git_commit is git_commit and quant.artifact.git_commit is git_commit


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_commit_dirty_marker_and_no_repository(tmp_path):
    assert git_commit(tmp_path) is None                       # not a checkout
    repo = tmp_path / "r"
    repo.mkdir()
    env = ["-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / "a.txt").write_text("1\n")
    subprocess.run(["git", "-C", str(repo), "add", "a.txt"], check=True)
    subprocess.run(["git", "-C", str(repo), *env, "commit", "-q", "-m", "x"], check=True)
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert git_commit(repo) == head
    (repo / "untracked.txt").write_text("ignored\n")          # untracked files do not make it dirty
    assert git_commit(repo) == head
    (repo / "a.txt").write_text("2\n")
    assert git_commit(repo) == head + DIRTY_SUFFIX == head + "-dirty"
