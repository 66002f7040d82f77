"""Which code made a result (mqncqr.provenance): the commit of the project's checkout and
whether its tracked files differ, or nothing where the package is not in one."""

import subprocess

import pytest

from mqncqr.provenance import PACKAGE_DIR, commit, source

pytestmark = pytest.mark.skipif(
    subprocess.run(["git", "--version"], capture_output=True).returncode != 0,
    reason="git is not installed")


def git(folder, *args):
    return subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True,
                          check=True).stdout.strip()


def checkout(root, package="src/mqncqr"):
    """A git repository with one commit holding `package`/__init__.py."""
    (root / package).mkdir(parents=True)
    (root / package / "__init__.py").write_text("x = 1\n")
    git(root, "init", "-q")
    git(root, "add", ".")
    git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    return root / package


def test_a_checkout_gives_its_head_and_whether_tracked_files_changed(tmp_path):
    package = checkout(tmp_path)
    head = git(tmp_path, "rev-parse", "HEAD")
    assert len(head) == 40
    assert source(package) | {"mqncqr_version": None} == {
        "mqncqr_version": None, "commit": head, "modified": False}
    (tmp_path / "notes.txt").write_text("untracked\n")  # untracked files do not count
    assert source(package)["modified"] is False
    (package / "__init__.py").write_text("x = 2\n")
    assert source(package) | {"mqncqr_version": None} == {
        "mqncqr_version": None, "commit": head, "modified": True}


def test_outside_the_project_s_checkout_there_is_no_commit(tmp_path):
    (tmp_path / "plain" / "mqncqr").mkdir(parents=True)  # an installed copy, no git
    assert source(tmp_path / "plain" / "mqncqr")["commit"] is None
    other = checkout(tmp_path / "other", package="lib/mqncqr")  # some other repository
    assert source(other) == source(tmp_path / "plain" / "mqncqr")
    assert source(other)["modified"] is None and source(other)["mqncqr_version"]


def test_this_package_is_read_from_its_own_checkout_when_it_is_one():
    top = subprocess.run(["git", "-C", str(PACKAGE_DIR), "rev-parse", "--show-toplevel"],
                         capture_output=True, text=True)
    record = source()
    if top.returncode == 0 and (PACKAGE_DIR.parent.parent.resolve()
                                == type(PACKAGE_DIR)(top.stdout.strip()).resolve()):
        assert record["commit"] == git(PACKAGE_DIR, "rev-parse", "HEAD")
        assert isinstance(record["modified"], bool)
    else:
        assert record["commit"] is None
    assert commit() == (record["commit"] or "unknown")  # what the scripts' records cite
