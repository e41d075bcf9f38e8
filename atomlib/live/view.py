"""The live view: a notebook widget that watches a training run, an evaluation or a build as it happens.

Usage (in a notebook; ``scope`` any backend, ``env`` an :class:`~atomlib.env.AtomManipulationEnv` on it)::

    view = LiveView()
    scope = view.open("nanonis", host="192.168.1.20")        # on the view's instrument thread; sets ARMED etc.
    view                                                     # display it
    view.run_training(env, episodes=50, out_dir="run")       # returns at once; Stop ends it, resumable
    view.wait()                                              # (papermill, scripts) until the run has ended

Threads. Runs go on the view's instrument thread (:meth:`LiveView.start` and the ``run_*`` helpers), so the
kernel stays free to take the Stop button's click. It is one thread for the view's whole life: a driver bound to
the thread that made it (Createc's COM proxy) is opened there with :meth:`LiveView.open` and used there, by the
runs and by :meth:`LiveView.call` for anything else (a scan from a notebook cell). A backend without such a
binding (the simulator, Nanonis) may also be opened anywhere and handed to ``LiveView(scope)``; a button press only sets the run's
:class:`~atomlib.events.StopToken`, which the loop checks between manipulations. The run's events go into the
:class:`~atomlib.live.model.LiveModel` under its lock; one renderer thread of the view, woken by them, updates the
labels at most every ``min_interval_s`` and redraws the figure (:class:`~atomlib.live.figure.LiveFigure`) for at
most ``max_draw_fraction`` of the time, and is the only writer of the widgets after they are built (the ipywidgets pattern for updating a widget from a background
thread), so the run never waits for a drawing and the widgets never see two writers. :meth:`LiveView.wait`
blocks the kernel: Stop clicks are then handled only after it returns (it can press Stop itself after a time).

DOM (the classes a browser test finds): the view's box ``atomlib-live``; the label ``atomlib-live-frame``
(``frame N``: scans shown so far); the button ``atomlib-live-stop`` (description ``Stop``); the label
``atomlib-live-mode`` (``DRY-RUN``, ``ARMED`` or ``SIMULATOR``); the label ``atomlib-live-status``
(``idle`` before any run, ``running``, then ``stopped``, ``finished`` or ``failed``); the figure's image
``atomlib-live-image``.

The mode indicator is set when the view is made and changes only through :meth:`LiveView.update_mode`, the call
that belongs to an explicit arm step; nothing polls it.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from typing import Any

import ipywidgets as widgets

from atomlib.agent.train import train
from atomlib.backends import command_mode, open_backend
from atomlib.events import StopToken
from atomlib.live.figure import LiveFigure
from atomlib.live.model import LiveModel, LiveState
from atomlib.planning.builder import Builder
from atomlib.policies import evaluate_policy

__all__ = ["LiveView"]

MODE_COLOURS = {"ARMED": "#f4a3a3", "DRY-RUN": "#fde39a", "SIMULATOR": "#d7e3f4"}
"""The indicator's background: red where commands reach an instrument."""

RunFn = Callable[..., Any]
"""A run: called with ``observer=`` (the view's model) and ``stop=`` (the run's StopToken) keyword arguments."""


class LiveView:
    """A notebook live view of one run at a time (see the module docstring).

    Parameters
    ----------
    scope : the Microscope the runs use; its :func:`~atomlib.backends.command_mode` sets the indicator.
    mode : the indicator's text instead (``DRY-RUN``, ``ARMED``, ``SIMULATOR``), for a view without a scope.
    window : episodes in the rolling metrics.
    min_interval_s : the least time between two updates of the labels and of the figure, s.
    max_draw_fraction : the figure is redrawn at most this fraction of the time (a redraw of some 0.1 s then
        comes at most every second), so that the run it shows is slowed little.
    figure_width_in, figure_height_in, dpi : the figure's size.
    """

    def __init__(self, scope: Any = None, *, mode: str | None = None, window: int = 20, min_interval_s: float = 0.25,
                 max_draw_fraction: float = 0.1, figure_width_in: float = 10.0, figure_height_in: float = 6.2,
                 dpi: int = 72) -> None:
        if isinstance(min_interval_s, bool) or not (isinstance(min_interval_s, int | float) and min_interval_s >= 0):
            raise ValueError(f"min_interval_s must be a number >= 0 (seconds), got {min_interval_s!r}")
        if isinstance(max_draw_fraction, bool) or not (isinstance(max_draw_fraction, int | float)
                                                       and 0 < max_draw_fraction <= 1):
            raise ValueError(f"max_draw_fraction must be a number in (0, 1], got {max_draw_fraction!r}")
        self.min_interval_s = float(min_interval_s)
        self.max_draw_fraction = float(max_draw_fraction)
        self.scope = scope
        self._wake = threading.Condition()
        self.model = LiveModel(window, mode or (command_mode(scope) if scope is not None else ""),
                               on_change=self._changed)
        self.figure = LiveFigure(figure_width_in, figure_height_in, dpi)
        self.stop_token: StopToken | None = None
        self.result: Any = None
        self.error: BaseException | None = None
        self._future: Future | None = None
        # One instrument thread for every run and call of this view (a COM driver lives on one thread).
        self._worker_ident: int | None = None
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="atomlib-live-instrument",
                                          initializer=self._remember_worker)
        self._closed = False
        self._draw_lock = threading.Lock()  # one writer of the figure and the widgets at a time
        self._build_widgets()
        self._shown = LiveState(version=-1)
        self._figure_version = -1
        self._draw_s = 0.0  # how long the last figure took to draw, s
        self.flush()
        self._renderer = threading.Thread(target=self._render_loop, name="atomlib-live-render", daemon=True)
        self._renderer.start()

    # -- widgets ----------------------------------------------------------------------------------------------
    def _build_widgets(self) -> None:
        self.frame_label = widgets.Label("frame 0")
        self.frame_label.add_class("atomlib-live-frame")
        self.mode_label = widgets.Label("")
        self.mode_label.add_class("atomlib-live-mode")
        self.status_label = widgets.Label("idle")
        self.status_label.add_class("atomlib-live-status")
        self.stop_button = widgets.Button(description="Stop", button_style="danger", disabled=True,
                                          tooltip="end the run after the manipulation in flight (resumable)")
        self.stop_button.add_class("atomlib-live-stop")
        self.stop_button.on_click(lambda _button: self.stop())
        self.metrics_label = widgets.Label("")
        self.image = widgets.Image(format="png")
        self.image.add_class("atomlib-live-image")
        for label in (self.mode_label, self.status_label, self.frame_label, self.metrics_label):
            label.layout.margin = "0 1.5em 0 0"
            label.layout.flex = "0 0 auto"  # never squeezed: the bar wraps instead
        self.mode_label.style.font_weight = "bold"
        self.mode_label.layout.padding = "0 0.5em"
        bar = widgets.HBox([self.mode_label, self.status_label, self.frame_label, self.metrics_label,
                            self.stop_button], layout=widgets.Layout(align_items="center", flex_flow="row wrap"))
        self.widget = widgets.VBox([bar, self.image])
        self.widget.add_class("atomlib-live")

    def _repr_mimebundle_(self, **kwargs: Any) -> Any:
        return self.widget._repr_mimebundle_(**kwargs)

    # -- the instrument thread ---------------------------------------------------------------------------------
    def call(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)`` on the view's instrument thread, waiting for its result (its exception).

        A driver bound to the thread that made it (Createc's COM proxy) must be opened and used there: open it
        with :meth:`open` and call it through here (``view.call(scope.scan, region, bias_mV)``).
        """
        if threading.get_ident() == self._worker_ident:
            return fn(*args, **kwargs)
        if self.running:
            raise RuntimeError("a run is going in this live view: Stop it or wait() for it first")
        return self._submit(fn, *args, **kwargs).result()

    def open(self, backend: str, **options: Any) -> Any:
        """Open a backend (:func:`atomlib.backends.open_backend`) on the instrument thread; it becomes the
        view's scope and sets the indicator. Returns the scope."""
        self.scope = self.call(open_backend, backend, **options)
        self.update_mode()
        return self.scope

    def _submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future:
        if self._closed:
            raise RuntimeError("this live view is closed; make a new one")
        return self._worker.submit(fn, *args, **kwargs)

    def _remember_worker(self) -> None:
        self._worker_ident = threading.get_ident()

    # -- runs -------------------------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        """Whether a run is going."""
        return self._future is not None and not self._future.done()

    def start(self, fn: RunFn, *args: Any, **kwargs: Any) -> None:
        """Run ``fn(*args, observer=model, stop=token, **kwargs)`` on the instrument thread; returns at once.

        Raises RuntimeError while another run of this view is going. The return value goes to
        :attr:`result`, an exception to :attr:`error` (and is raised again by :meth:`wait`).
        """
        if self.running:
            raise RuntimeError("a run is going in this live view: Stop it or wait() for it first")
        token = StopToken()
        self.stop_token = token
        self.result, self.error = None, None
        self.model.begin_run()

        def work() -> None:
            try:
                self.result = fn(*args, observer=self.model, stop=token, **kwargs)
            except BaseException as exc:  # noqa: BLE001 - reported in the view and raised again by wait()
                self.error = exc
                self.model.set_status("failed", "".join(traceback.format_exception_only(exc)).strip())
                return
            s = self.model.snapshot()
            stopped = s.ended == "stopped" or (token.requested and s.ended == "")
            self.model.set_status("stopped" if stopped else "finished")

        self._future = self._submit(work)
        self._changed()  # the Stop button is live now

    def run_training(self, env: Any, **train_kwargs: Any) -> None:
        """:func:`atomlib.agent.train.train` on ``env`` in the background (``episodes=`` required; ``out_dir``
        and ``resume=True`` to continue a stopped run)."""
        train_kwargs.setdefault("progress", False)
        self.start(train, env, **train_kwargs)

    def run_evaluation(self, policy: Any, env: Any, episodes: int, seed: int | None = 0,
                       **kwargs: Any) -> None:
        """:func:`atomlib.policies.evaluate_policy` in the background."""
        kwargs.setdefault("progress", False)
        self.start(evaluate_policy, policy, env, episodes, seed, **kwargs)

    def run_build(self, design: Any, scope: Any = None, **builder_kwargs: Any) -> None:
        """A :class:`~atomlib.planning.builder.Builder` of ``design`` on ``scope`` (default the view's) in the
        background; the result is the :class:`~atomlib.planning.records.BuildResult` (``out_dir`` and
        ``resume=True`` continue a stopped build)."""
        mic = scope if scope is not None else self.scope
        if mic is None:
            raise ValueError("run_build needs a microscope: pass scope= here or to LiveView(scope)")
        builder_kwargs.setdefault("progress", False)
        self.start(lambda observer, stop: Builder(mic, design, observer=observer, stop=stop, **builder_kwargs).run())

    def stop(self) -> None:
        """Ask the run to end after the manipulation in flight (what the Stop button does)."""
        if self.stop_token is not None:
            self.stop_token.request()
        self._changed()

    def wait(self, timeout_s: float | None = None, *, stop_after: bool = True) -> Any:
        """Block until the run ends and return its result; raise its exception, if it raised one.

        ``timeout_s``: after that long, press Stop (``stop_after``) and wait for the manipulation in flight,
        or (``stop_after=False``) return None with the run still going. The widgets are brought up to date
        before returning.
        """
        f = self._future
        if f is not None:
            futures_wait([f], timeout_s)
            if not f.done() and stop_after:
                self.stop()
                futures_wait([f])
            if not f.done():
                return None
        self.flush()
        if self.error is not None:
            raise self.error
        return self.result

    def update_mode(self, scope: Any = None) -> str:
        """Read the command mode of ``scope`` (default the view's) again: the call of an explicit arm step."""
        if scope is not None:
            self.scope = scope
        if self.scope is None:
            raise ValueError("update_mode needs a microscope: pass scope= here or to LiveView(scope)")
        mode = command_mode(self.scope)
        self.model.set_mode(mode)
        self.flush(figure=False)  # the indicator at once
        return mode

    def close(self) -> None:
        """Ask a run to stop, wait for it, end the instrument and renderer threads and close the widgets (a
        scope opened with :meth:`open` stays open: close it first, with ``view.call(scope.close)``)."""
        self.stop()
        self._worker.shutdown(wait=True)
        self._closed = True
        self._changed()
        self._renderer.join(timeout=5)
        self.widget.close()

    # -- rendering --------------------------------------------------------------------------------------------
    def _changed(self) -> None:
        with self._wake:
            self._wake.notify()

    def _render_loop(self) -> None:
        last_labels = last_figure = 0.0
        while not self._closed:
            figure_due = last_figure + max(self.min_interval_s, self._draw_s / self.max_draw_fraction)
            with self._wake:
                self._wake.wait_for(self._has_news, timeout=max(0.05, figure_due - time.perf_counter())
                                    if self._figure_pending() else 1.0)
            if self._closed:
                break
            pause = last_labels + self.min_interval_s - time.perf_counter()
            if pause > 0:
                time.sleep(pause)  # throttle: what arrives meanwhile is shown in one go
            now = time.perf_counter()
            last_labels = now
            # The figure of a run that has ended is drawn at once: it is the one that stays.
            draw = self._figure_pending() and (now >= figure_due or self.model.snapshot().status != "running")
            if draw:
                last_figure = now
            try:
                self.flush(figure=draw)
            except Exception:  # noqa: BLE001 - a drawing error must not end the view; shown, run unaffected
                self.status_label.value = "failed to draw: " + traceback.format_exc(limit=1).splitlines()[-1]

    def _has_news(self) -> bool:
        s = self.model.snapshot()
        return self._closed or s.version != self._shown.version or self._stop_button_stale()

    def _figure_pending(self) -> bool:
        return self.model.snapshot().figure_version != self._figure_version

    def _stop_button_stale(self) -> bool:
        return self.stop_button.disabled != self._stop_disabled()

    def _stop_disabled(self) -> bool:
        return not self.running or (self.stop_token is not None and self.stop_token.requested)

    def flush(self, figure: bool = True) -> None:
        """Bring the widgets (and, with ``figure``, the figure) up to date with the model now; the renderer does
        this on its own, throttled."""
        with self._draw_lock:
            s = self.model.snapshot()
            if figure and s.figure_version != self._figure_version:
                t0 = time.perf_counter()
                self.image.value = self.figure.png(s)
                self._draw_s = time.perf_counter() - t0
                self._figure_version = s.figure_version
            self.frame_label.value = f"frame {s.frames}"
            self.mode_label.value = s.mode
            self.mode_label.style.background = MODE_COLOURS.get(s.mode, "")
            self.status_label.value = s.status
            self.metrics_label.value = _metrics_text(s)
            self.stop_button.disabled = self._stop_disabled()
            self._shown = s


def _metrics_text(s: LiveState) -> str:
    """One line of the latest numbers: episodes, rolling success, error, scans per manipulation."""
    if not s.episodes:
        return f"{s.manipulations} manipulations" if s.manipulations else ""
    err = s.rolling_error_nm[-1]
    err_text = "–" if math.isnan(err) else f"{err:.3f} nm"
    return (f"episodes {s.episodes}: success {s.rolling_success[-1]:.2f}, error {err_text}, "
            f"scans/manipulation {s.rolling_scans_per_manipulation[-1]:.2f} (reset scans included)")
