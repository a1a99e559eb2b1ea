"""Progress bars of the Python API: tqdm's auto mode (a widget in Jupyter, text on a terminal).

A bar is shown in a notebook always and on a terminal only (``disable=None``: not when stderr is
a file or a pipe), and never with ``progress=False``. The library's compute functions take
callbacks (``progress(stage)`` or ``progress(stage, done, total)``); these classes are such
callbacks, and close their bar when used as context managers.
"""

from __future__ import annotations

from collections.abc import Callable


def _tqdm(**kwargs):
    from tqdm.auto import tqdm

    try:
        return tqdm(**kwargs)
    except ImportError:  # a notebook without ipywidgets: the text bar still works
        from tqdm.std import tqdm as text_tqdm

        return text_tqdm(**kwargs)


class StageBar:
    """One bar over named stages: ``bar(name)`` marks the stage ``name`` as started.

    Parameters
    ----------
    total : int
        Number of stages.
    desc : str
        What the bar is about.
    enabled : bool or callable
        ``False``: no bar; a callable is called with each stage's name instead of a bar.
    """

    def __init__(self, total: int, *, desc: str, enabled: bool | Callable = True):
        self.callback = enabled if callable(enabled) else None
        self.bar = None
        if enabled is True:
            self.bar = _tqdm(total=total, desc=desc, unit="stage", disable=None, leave=False)
        self.started = 0

    def __call__(self, name: str) -> None:
        if self.callback is not None:
            self.callback(name)
        if self.bar is not None:
            if self.started:
                self.bar.update(1)
            self.bar.set_description(name)
        self.started += 1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> StageBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CountBar:
    """A bar per stage of counted items: ``bar(stage, done, total)`` (bricks, lines, cells).

    Parameters
    ----------
    unit : str
        What is counted.
    enabled : bool or callable
        ``False``: no bar; a callable receives ``(stage, done, total)`` instead of a bar.
    """

    def __init__(self, *, unit: str, enabled: bool | Callable = True):
        self.callback = enabled if callable(enabled) else None
        self.enabled = enabled is True
        self.unit = unit
        self.bar = None
        self.stage = None

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.callback is not None:
            self.callback(stage, done, total)
        if not self.enabled:
            return
        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = _tqdm(total=total, desc=stage, unit=self.unit, disable=None, leave=False)
        self.bar.n = done
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> CountBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
