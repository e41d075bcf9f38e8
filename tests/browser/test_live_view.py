"""The live view as a user meets it: JupyterLab serving the notebook, opened in headless Chromium, Run All Cells
from the menu, the frame count rising and the scan image changing while the status says `running`, and Stop
ending the run.

The notebook runs in a scratch copy of its folder (with its parameter overrides injected after its
`parameters` cell), so nothing it or JupyterLab writes lands in git-tracked files. ``ATOMLIB_SCREENSHOTS=DIR``
copies the screenshots there (``docs/img`` for the README)."""

import json
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from .conftest import ROOT, start_lab

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class NotebookUnderTest:
    """A notebook whose output holds one live view, and how the test runs it."""

    path: Path
    """The notebook; its whole folder is copied to a scratch folder and served from there."""
    parameters: dict = field(default_factory=dict)
    """Overrides injected after the notebook's `parameters` cell (papermill's way), in the scratch copy only."""
    mode: str = "SIMULATOR"
    """What the view's mode indicator must say."""
    view_index: int = 0
    """Which live view of the notebook's outputs runs (0: the first shown)."""


# The notebook the test drives: the microscope notebook on the simulator, its evaluation skipped and its training
# left going (the kernel free for the Stop click); the view that runs is the second shown, at the notebook's end.
# The stand-in (live_standin.ipynb, {"frame_interval_s": 0.3}) proves the harness alone.
LIVE_NOTEBOOK = NotebookUnderTest(
    ROOT / "notebooks" / "microscope.ipynb",
    {"backend": "sim", "episodes": 0, "train_episodes": 5000, "wait_for_training": False, "scan_pixels": 64},
    view_index=1,
)

MODES = ("DRY-RUN", "ARMED", "SIMULATOR")
FRAME_INCREASES = 2  # the frame counter must go up at least this often while the status says `running`
KERNEL_IDLE_S = 120.0  # page load and kernel start
KERNEL_SETTLES_S = 1.0  # the kernel must stay idle this long before Run All Cells
VIEW_APPEARS_S = 180.0  # Run All Cells until the live view is shown: imports, connecting, the first scan
RUN_STARTS_S = 60.0  # the view shown until the status says `running`
NEXT_FRAME_S = 60.0  # between two frames
IMAGE_CHANGES_S = 60.0  # the scan image's first change since the run started
STOP_TAKES_S = 30.0  # Stop until the status says `stopped`: the scan in progress may finish first
AFTER_STOP_S = 1.5  # no frame may arrive in this long after `stopped`
SCREENSHOTS_ENV = "ATOMLIB_SCREENSHOTS"


def prepare_notebook_folder(notebook: NotebookUnderTest, scratch: Path) -> Path:
    """Copy the notebook's folder into ``scratch`` and inject the parameter overrides into the copy."""
    if not notebook.path.is_file():
        raise FileNotFoundError(f"notebook under test {notebook.path} does not exist")
    if notebook.mode not in MODES:
        raise ValueError(f"mode {notebook.mode!r} is not one of {MODES}")
    folder = scratch / notebook.path.parent.name
    shutil.copytree(notebook.path.parent, folder, ignore=shutil.ignore_patterns(".ipynb_checkpoints", "__pycache__"))
    if notebook.parameters:
        from papermill.iorw import load_notebook_node
        from papermill.parameterize import parameterize_notebook

        target = folder / notebook.path.name
        nb = parameterize_notebook(load_notebook_node(str(target)), notebook.parameters)
        target.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n")
    return folder


def _wait_until(read, done, timeout_s: float, what: str):
    """Poll ``read()`` until ``done(value)``; fail naming ``what`` and the last value seen."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = read()
        if done(value):
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout_s:.0f} s (last seen: {value!r})")
        time.sleep(0.1)


# The notebook's kernel as its toolbar shows it: the kernel's name, then its status. Right after the page loads
# the status says `idle` with "No Kernel"; Run All Cells then would ask which kernel to start.
KERNEL_STATE_JS = """() => {
  const panel = document.querySelector('.jp-NotebookPanel');
  const name = panel && panel.querySelector('.jp-Toolbar-kernelName');
  const state = panel && panel.querySelector('.jp-Notebook-ExecutionIndicator');
  return [name ? name.textContent.trim() : '', state ? state.dataset.status : ''];
}"""


def _kernel_ready(page) -> bool:
    name, state = page.evaluate(KERNEL_STATE_JS)
    return bool(name) and name != "No Kernel" and state == "idle"


def _open_and_run_all(page, lab, name: str) -> None:
    page.goto(lab.notebook_url(name))
    deadline = time.monotonic() + KERNEL_IDLE_S
    while not (_kernel_ready(page) and (time.sleep(KERNEL_SETTLES_S) or _kernel_ready(page))):
        if time.monotonic() > deadline:
            dialogs = page.locator(".jp-Dialog").all_inner_texts()
            pytest.fail(f"the notebook's kernel is not idle after {KERNEL_IDLE_S:.0f} s (name, status: "
                        f"{page.evaluate(KERNEL_STATE_JS)}; is the `atomlib` kernel registered? `make kernel`); "
                        f"dialogs: {dialogs}")
        time.sleep(0.2)
    page.locator("#jp-MainMenu .lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click()
    page.locator(".lm-Menu .lm-Menu-itemLabel", has_text=re.compile(r"^Run All Cells$")).click()


def _tracebacks(page) -> list[str]:
    """The error outputs of the notebook's cells (JupyterLab renders them as stderr text, like warnings)."""
    texts = page.locator('.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]').all_inner_texts()
    return [text for text in texts if "Traceback (most recent call last)" in text]


def _frame_number(text: str) -> int:
    match = re.fullmatch(r"frame (\d+)", text.strip())
    if not match:
        pytest.fail(f"the frame label says {text!r}, not 'frame N'")
    return int(match.group(1))


@pytest.mark.slow
@pytest.mark.browser
def test_live_view_shows_frames_while_running_and_stop_ends_the_run(tmp_path, browser_page):
    page = browser_page
    folder = prepare_notebook_folder(LIVE_NOTEBOOK, tmp_path)
    shots = tmp_path / "screenshots"
    shots.mkdir()
    with start_lab(folder, tmp_path) as lab:
        try:
            started = time.monotonic()
            _open_and_run_all(page, lab, LIVE_NOTEBOOK.path.name)
            kernel_ready_s = time.monotonic() - started
            view = page.locator(".atomlib-live").nth(LIVE_NOTEBOOK.view_index)
            _wait_until(lambda: (view.is_visible(), _tracebacks(page)), lambda vt: vt[0] or vt[1], VIEW_APPEARS_S,
                        "the live view after Run All Cells")
            assert not _tracebacks(page), f"a cell raised before the live view showed:\n{_tracebacks(page)[0]}"
            view_shown_s = time.monotonic() - started
            frame, status = view.locator(".atomlib-live-frame"), view.locator(".atomlib-live-status")
            mode, stop = view.locator(".atomlib-live-mode"), view.locator("button.atomlib-live-stop")
            image = view.locator(".atomlib-live-image").first
            assert image.count(), "the live view has no element with class atomlib-live-image (the scan image)"
            assert mode.inner_text().strip() == LIVE_NOTEBOOK.mode
            assert stop.inner_text().strip() == "Stop"

            # The status may say `idle` until the notebook starts the run; each new frame must then arrive while
            # it says `running`.
            _wait_until(lambda: status.inner_text().strip(), lambda s: s == "running", RUN_STARTS_S,
                        "the status saying 'running'")
            first_image = image.screenshot()
            seen = [_frame_number(frame.inner_text())]
            for _ in range(FRAME_INCREASES):
                text, state = _wait_until(
                    lambda: (frame.inner_text(), status.inner_text().strip()),
                    lambda fs: _frame_number(fs[0]) > seen[-1] or fs[1] != "running",
                    NEXT_FRAME_S, f"a frame after {seen[-1]} while running",
                )
                assert state == "running", f"status {state!r} after frames {seen}, before {FRAME_INCREASES} more"
                seen.append(_frame_number(text))
            # The scan image must change as well (a view may redraw its figure less often than the counter).
            state = _wait_until(lambda: (image.screenshot() != first_image, status.inner_text().strip()),
                                lambda cs: cs[0] or cs[1] != "running", IMAGE_CHANGES_S,
                                f"the scan image changing from the one shown at frame {seen[0]}")
            assert state == (True, "running"), f"the scan image did not change while running (status {state[1]!r})"
            view.screenshot(path=shots / "live_view.png")
            page.screenshot(path=shots / "live_view_page.png")

            stop.click()
            _wait_until(lambda: status.inner_text().strip(), lambda s: s == "stopped", STOP_TAKES_S,
                        "the status saying 'stopped' after Stop")
            last = _frame_number(frame.inner_text())
            time.sleep(AFTER_STOP_S)
            assert _frame_number(frame.inner_text()) == last, "frames still arrive after the run stopped"
            view.screenshot(path=shots / "live_view_stopped.png")
        except BaseException:
            page.screenshot(path=shots / "failure.png")
            print(f"screenshots in {shots}; cell errors: {_tracebacks(page)}")
            print(f"JupyterLab's log ends:\n{lab.log_tail()}")
            raise
    print(f"kernel idle after {kernel_ready_s:.1f} s, live view after {view_shown_s:.1f} s, frames seen while "
          f"running: {seen}, stopped at frame {last}; screenshots in {shots}")

    if target := os.environ.get(SCREENSHOTS_ENV):
        target = Path(target) if Path(target).is_absolute() else ROOT / target
        target.mkdir(parents=True, exist_ok=True)
        for name in ("live_view.png", "live_view_stopped.png"):
            shutil.copy(shots / name, target / name)
