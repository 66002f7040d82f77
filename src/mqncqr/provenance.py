"""Which code made a result: the installed mqncqr's version and, where the package is run from
a git checkout of the project, the commit and whether tracked files differ from it. A run's
config.json and `mqncqr bench` record it, so every number can be traced to its code."""

from __future__ import annotations

import functools
import importlib.metadata
import subprocess
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def mqncqr_version() -> str:
    try:
        return importlib.metadata.version("mqncqr")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _git(folder: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True,
                          check=True, timeout=30).stdout.strip()


def source(package_dir: Path = PACKAGE_DIR) -> dict:
    """{"mqncqr_version", "commit", "modified"}: `commit` is HEAD of the checkout whose
    `src/mqncqr` is `package_dir`, `modified` whether its tracked files differ from it; both
    None where the package is not in such a checkout (an installed wheel) or git is absent."""
    record = {"mqncqr_version": mqncqr_version(), "commit": None, "modified": None}
    try:
        top = Path(_git(package_dir, "rev-parse", "--show-toplevel"))
        if (top / "src" / "mqncqr").resolve() != Path(package_dir).resolve():
            return record  # inside some other repository
        record["commit"] = _git(top, "rev-parse", "HEAD")
        record["modified"] = bool(_git(top, "status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        pass
    return record


@functools.cache
def this_source() -> dict:
    """`source()` of the running package, read once per process."""
    return source()


def commit() -> str:
    """HEAD of the running code's checkout, or "unknown" (what the scripts' records cite)."""
    return this_source()["commit"] or "unknown"
