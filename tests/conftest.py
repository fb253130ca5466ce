"""Shared pytest fixtures for lumocap's test suite (generic: any package may use them).

Fixtures
--------
free_port
    A function returning a TCP port that was free a moment ago.
endpoint
    A function returning a fresh ``tcp://127.0.0.1:PORT`` endpoint.
run_cli
    ``run_cli(*args, timeout=60, check=True)`` runs ``python -m common.cli ARGS`` in a
    subprocess and returns the ``CompletedProcess`` (text output); a command that
    does not finish within ``timeout`` seconds fails the test (never hangs).
spawn_cli
    ``spawn_cli(*args)`` starts ``python -m common.cli ARGS`` in the background and
    returns the ``Popen``; every process still running at the end of the test is
    terminated (SIGTERM, then SIGKILL).
shared_data
    Path of ``<repo>/../shared/data``; the test is skipped with a reason when absent.
wait_until
    ``wait_until(predicate, timeout=10, interval=0.05, what="...")`` polls until
    ``predicate()`` is truthy, failing the test after ``timeout`` seconds.
node_kernels
    Session fixture for tests that start several node processes at once: compiles (or loads
    from numba's on-disk cache) the kernels the capture and reconstruct nodes warm up, once,
    in the pytest process, so that the nodes load them instead of each compiling its own copy.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO / ".." / "shared" / "data"
PYTHON = sys.executable


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@pytest.fixture
def free_port():
    from common.transport import free_port as _free_port

    used: set[int] = set()

    def get() -> int:
        for _ in range(100):
            p = _free_port()
            if p not in used:
                used.add(p)
                return p
        raise RuntimeError("no free port")

    return get


@pytest.fixture
def endpoint(free_port):
    return lambda: f"tcp://127.0.0.1:{free_port()}"


@pytest.fixture
def run_cli():
    def run(*args, timeout: float = 60, check: bool = True, input: str | None = None,
            cwd: str | Path | None = None) -> subprocess.CompletedProcess:
        cmd = [PYTHON, "-m", "common.cli", *map(str, args)]
        try:
            cp = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                env=_env(), input=input, cwd=cwd)
        except subprocess.TimeoutExpired as e:
            pytest.fail(f"`lumocap {' '.join(map(str, args))}` did not finish within {timeout} s;"
                        f"\nstdout: {e.stdout}\nstderr: {e.stderr}")
        if check and cp.returncode != 0:
            pytest.fail(f"`lumocap {' '.join(map(str, args))}` exited {cp.returncode}"
                        f"\nstdout: {cp.stdout}\nstderr: {cp.stderr}")
        return cp

    return run


@pytest.fixture
def spawn_cli():
    procs: list[subprocess.Popen] = []

    def spawn(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
              module: str = "common.cli") -> subprocess.Popen:
        cmd = [PYTHON, "-m", module, *map(str, args)]
        p = subprocess.Popen(cmd, stdout=stdout, stderr=stderr, text=True, env=_env())
        procs.append(p)
        return p

    yield spawn
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data {SHARED_DATA} is absent")
    return SHARED_DATA.resolve()


@pytest.fixture
def wait_until():
    def wait(pred, timeout: float = 10.0, interval: float = 0.05, what: str = "condition"):
        t_end = time.monotonic() + timeout
        while True:
            v = pred()
            if v:
                return v
            if time.monotonic() > t_end:
                pytest.fail(f"timed out after {timeout} s waiting for {what}")
            time.sleep(interval)

    return wait


@pytest.fixture
def make_studio(tmp_path, free_port):
    """``make_studio(cameras=("cam1", "cam2"), name="test", extra="")`` writes a studio TOML
    whose every endpoint (cameras, reconstruct, tracker/synth and their control sockets,
    recorder status) is a free local port, and returns its path.  ``extra`` is appended
    verbatim (more keys for the sections it opens)."""
    def make(cameras=("cam1", "cam2"), name: str = "test", source: str = "sim:default",
             extra: str = "", path: Path | None = None) -> Path:
        ep = lambda: f"tcp://127.0.0.1:{free_port()}"  # noqa: E731
        lines = ["[studio]", f'name = "{name}"', "rate_hz = 60",
                 f'recorder_publish = "{ep()}"', ""]
        for c in cameras:
            lines += ["[[camera]]", f'id = "{c}"', f'source = "{source}"',
                      f'publish = "{ep()}"', ""]
        lines += ["[reconstruct]", f'publish = "{ep()}"', "",
                  "[tracker]", f'publish = "{ep()}"', f'control = "{ep()}"', "",
                  "[synth]", f'publish = "{ep()}"', f'command = "{ep()}"', "", extra]
        p = path or tmp_path / "studio.toml"
        p.write_text("\n".join(lines) + "\n")
        return p

    return make


@pytest.fixture(scope="session")
def node_kernels():
    """The capture node's detector specialisation (the one its start-up warm-up uses: uint8,
    writeable, aligned) and the reconstruct node's kernels, in numba's cache before a test
    starts nodes.  On a cold cache (fresh clone, CI) nodes started together would each compile
    their own copy, at once: about 40 s of CPU per capture node for ``detect_select`` (measured
    on the 2-core CI machine), which a short live window does not survive.  In the full suite
    the kernel tests have compiled these already, and this costs well under a second."""
    from common.demo import warm_node_kernels

    warm_node_kernels()
