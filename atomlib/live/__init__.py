"""A live view for notebooks: the latest scan, target, plan, tip path and trace, rolling metrics, a Stop button.

:class:`~atomlib.live.model.LiveModel` holds what to show (the logic, tested without a browser);
:class:`~atomlib.live.figure.LiveFigure` draws it; :class:`~atomlib.live.view.LiveView` is the ipywidgets view
that runs training, evaluations and builds in the background (see :mod:`atomlib.live.view`).
"""

from atomlib.live.figure import LiveFigure
from atomlib.live.model import MODES, STATUSES, LiveModel, LiveState
from atomlib.live.view import LiveView

__all__ = ["MODES", "STATUSES", "LiveFigure", "LiveModel", "LiveState", "LiveView"]
