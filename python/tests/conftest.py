"""Shared fixtures: the ``hvacrl`` command line, to check the package against it."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


def pytest_sessionstart(session):
    """Under `cargo test` (python/rust/pytest.rs), the package must be the staged build."""
    staged = os.environ.get("HVACRL_STAGED")
    if staged:
        import hvacrl

        got = pathlib.Path(hvacrl.__file__).resolve().parent
        if got != pathlib.Path(staged).resolve():
            raise pytest.UsageError(f"imported hvacrl from {got}, expected the staged {staged}")


def _find_cli():
    named = os.environ.get("HVACRL_BIN")
    if named:
        return pathlib.Path(named)
    found = [REPO / "target" / p / "hvacrl" for p in ("release", "debug")]
    found = [p for p in found if p.exists()]
    # The newest build: the one that matches the tree best.
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


class Cli:
    """Runs ``hvacrl`` in a directory of its own (so a saved fit elsewhere is not read)."""

    def __init__(self, binary: pathlib.Path, cwd: pathlib.Path):
        self.binary = binary
        self.cwd = cwd

    def run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        p = subprocess.run(
            [str(self.binary), *args],
            cwd=self.cwd,
            capture_output=True,
            text=True,
            env={**os.environ, "RAYON_NUM_THREADS": "1"},
        )
        if check and p.returncode != 0:
            raise AssertionError(f"hvacrl {' '.join(args)} failed:\n{p.stderr}")
        return p

    def json(self, *args: str):
        return json.loads(self.run(*args, "--json").stdout)


@pytest.fixture(scope="session")
def cli_binary():
    b = _find_cli()
    if b is None or not b.exists():
        msg = "the hvacrl binary: set HVACRL_BIN or build it (cargo build)"
        if os.environ.get("HVACRL_REQUIRE_CLI") == "1":
            pytest.fail(f"HVACRL_REQUIRE_CLI=1 but no {msg}")
        pytest.skip(f"no {msg}")
    return b


@pytest.fixture
def cli(cli_binary, tmp_path, monkeypatch):
    """The CLI, and this process, both in a fresh directory."""
    monkeypatch.chdir(tmp_path)
    return Cli(cli_binary, tmp_path)


@pytest.fixture(scope="session")
def labels(cli_binary, tmp_path_factory):
    """``hvacrl labels build``'s labels.bin, read back."""
    import hvacrl

    out = tmp_path_factory.mktemp("labels")
    Cli(cli_binary, out).run("labels", "build", "--out", str(out / "ds"))
    return hvacrl.read_labels(str(out / "ds" / "labels.bin"))
