"""The browser harness: a JupyterLab server on a free loopback port, serving a scratch copy of a notebook folder,
and headless Chromium from the system's packages driven by Playwright (no browser download).

Missing tools fail the test with the install line; ``ATOMLIB_SKIP_BROWSER=1`` opts out (the tests then skip,
saying so)."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SKIP_ENV = "ATOMLIB_SKIP_BROWSER"
CHROMIUM_ENV = "ATOMLIB_CHROMIUM"
INSTALL_HINT = (
    "install the system browser with `apt-get update && apt-get install -y chromium` (Playwright drives it; "
    "no `playwright install` download is needed) and the Python package with `make` (environment.lock pins "
    f"playwright); or set {SKIP_ENV}=1 to skip the browser tests"
)
SERVER_START_S = 90.0
# JupyterLab front-end plugins that pop up over the notebook: the news consent toast and the update check.
DISABLED_PLUGINS = ["@jupyterlab/apputils-extension:announcements"]


def _missing(what: str) -> None:
    if os.environ.get(SKIP_ENV) == "1":
        pytest.skip(f"{what}; skipped because {SKIP_ENV}=1")
    pytest.fail(f"{what}: {INSTALL_HINT}", pytrace=False)


@pytest.fixture(scope="session")
def chromium_path() -> str:
    """The system Chromium (``$ATOMLIB_CHROMIUM`` or ``chromium`` on PATH); fails naming the install line."""
    if given := os.environ.get(CHROMIUM_ENV):
        if not os.access(given, os.X_OK):
            _missing(f"{CHROMIUM_ENV}={given!r} is not an executable Chromium")
        return given
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if not path:
        _missing("no system Chromium: neither `chromium` nor `chromium-browser` is on PATH")
    return path


@pytest.fixture
def browser_page(chromium_path, tmp_path):
    """A Playwright page in headless system Chromium; the browser closes after the test."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("the Python package playwright is not installed")
    # Root cannot use Chromium's sandbox (it needs an unprivileged user namespace); a container's small
    # /dev/shm crashes tabs, so shared memory goes to /tmp.
    args = ["--disable-dev-shm-usage"] + (["--no-sandbox"] if os.geteuid() == 0 else [])
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium_path, headless=True, args=args)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            yield page
        finally:
            browser.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass(frozen=True)
class LabServer:
    """A running JupyterLab: its base URL, token, the folder it serves and its log file."""

    url: str
    token: str
    root_dir: Path
    log_path: Path

    def notebook_url(self, name: str) -> str:
        # `reset` starts from an empty workspace: nothing a previous session left open comes back.
        return f"{self.url}/lab/tree/{name}?reset&token={self.token}"

    def log_tail(self, n_chars: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-n_chars:]


def _wait_ready(proc: subprocess.Popen, status_url: str, log_path: Path) -> None:
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"jupyter lab exited ({proc.returncode}):\n{log_path.read_text()[-4000:]}")
        try:
            with urllib.request.urlopen(status_url, timeout=2) as reply:
                if reply.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.3)
    raise RuntimeError(f"jupyter lab not ready after {SERVER_START_S:.0f} s:\n{log_path.read_text()[-4000:]}")


def _stop(proc: subprocess.Popen, shutdown_url: str) -> None:
    """Ask the server to shut down (it stops its kernels), then end its process group if it lingers."""
    try:
        urllib.request.urlopen(urllib.request.Request(shutdown_url, method="POST"), timeout=5).close()
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        pass
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@contextmanager
def start_lab(root_dir: Path, scratch: Path):
    """Start JupyterLab serving ``root_dir`` on a free loopback port with a fresh token; a context manager
    that yields the :class:`LabServer` and shuts the server down on exit (also when the test failed).

    Config, settings, workspaces and runtime files go under ``scratch``, so neither the user's JupyterLab
    setup nor a popup of its plugins gets in the way. Kernels import this checkout's atomlib (PYTHONPATH)."""
    token = os.urandom(16).hex()
    port = _free_port()
    config_dir = scratch / "jupyter-config"
    (config_dir / "labconfig").mkdir(parents=True)
    (config_dir / "labconfig" / "page_config.json").write_text(
        json.dumps({"disabledExtensions": {name: True for name in DISABLED_PLUGINS}})
    )
    env = dict(os.environ, JUPYTER_CONFIG_DIR=str(config_dir), JUPYTER_RUNTIME_DIR=str(scratch / "runtime"))
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(ROOT), env.get("PYTHONPATH", "")] if p)
    command = [
        sys.executable, "-m", "jupyterlab", "--no-browser", "--allow-root", "--ip=127.0.0.1", f"--port={port}",
        "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root_dir}",
        "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate", "--LabApp.news_url=",
        f"--LabApp.user_settings_dir={scratch / 'settings'}", f"--LabApp.workspaces_dir={scratch / 'workspaces'}",
    ]
    log_path = scratch / "jupyter-lab.log"
    url = f"http://127.0.0.1:{port}"
    with log_path.open("w") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        _wait_ready(proc, f"{url}/api/status?token={token}", log_path)
        yield LabServer(url, token, root_dir, log_path)
    finally:
        _stop(proc, f"{url}/api/shutdown?token={token}")
