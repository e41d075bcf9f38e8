"""Observers for the tests of run events: one that records, one that presses Stop after n manipulations."""

from atomlib.events import ManipulationDone


class Recorder:
    """Keeps every event it is given."""

    def __init__(self):
        self.events = []

    def __call__(self, event):
        self.events.append(event)

    def of(self, kind):
        return [e for e in self.events if isinstance(e, kind)]


class StopAfter(Recorder):
    """Records, and presses ``stop`` when the n-th manipulation is done."""

    def __init__(self, stop, n):
        super().__init__()
        self.stop, self.n = stop, n

    def __call__(self, event):
        super().__call__(event)
        if isinstance(event, ManipulationDone) and len(self.of(ManipulationDone)) == self.n:
            self.stop.request()
