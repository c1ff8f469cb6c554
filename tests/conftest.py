import os
import subprocess
import sys

import pytest

# Before anything imports torch: idle OpenMP workers must sleep, not spin (see btftorch.app).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: compiles kernels")


def _run_cli(*args: str, cwd, env: dict | None = None) -> subprocess.CompletedProcess:
    """`python -m btftorch ARGS` in cwd, as a user runs it (HYDRA_FULL_ERROR unset), output captured."""
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HYDRA_FULL_ERROR": "", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "btftorch", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


@pytest.fixture
def run_cli():
    return _run_cli


@pytest.fixture
def cli_refusal():
    """Runs the command and checks the contract for a user's mistake: exit status 2 and one
    message, no traceback; returns stdout + stderr for the test to look for the names in."""

    def refused(*args: str, cwd, env: dict | None = None) -> str:
        res = _run_cli(*args, cwd=cwd, env=env)
        out = res.stdout + res.stderr
        assert res.returncode == 2 and "Traceback" not in out, out
        return out

    return refused
