"""Widgets: sliders, toggles, a progress bar, and :class:`Panel` (widgets + an action + a view)."""

from __future__ import annotations

import base64
import contextlib
import io
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from PIL import Image

from geostyle_lab.errors import ConfigError
from geostyle_lab.widgets.figures import _cell, import_ipython


def import_ipywidgets():
    """``ipywidgets``, the panels' widgets; imported on first use and only here.

    Lazy because it is the notebooks extra: the widgets package imports without it, and its
    helpers that build no widget (sizes, figures, rounded numbers, the runs) work in plain Python.
    """
    import ipywidgets

    return ipywidgets


def slider(
    value: float,
    lo: float,
    hi: float,
    *,
    step: float | None = None,
    log: bool = False,
    integer: bool = False,
    description: str = "",
):
    """A slider with ``continuous_update=False`` (callbacks run on release, not while dragging).

    ``log=True`` gives a ``FloatLogSlider`` over ``[lo, hi]`` (both > 0) for weights spanning decades.
    """
    w = import_ipywidgets()

    style = {"description_width": "initial"}
    layout = w.Layout(width="420px")
    if integer:
        return w.IntSlider(
            value=int(value),
            min=int(lo),
            max=int(hi),
            step=int(step or 1),
            description=description,
            continuous_update=False,
            style=style,
            layout=layout,
        )
    if log:
        if lo <= 0 or hi <= 0:
            raise ConfigError(f"log slider {description!r}: bounds must be > 0, got [{lo}, {hi}]")
        return w.FloatLogSlider(
            value=max(value, lo),
            min=math.log10(lo),
            max=math.log10(hi),
            step=step or 0.1,
            base=10,
            description=description,
            continuous_update=False,
            style=style,
            layout=layout,
            readout_format=".3g",
        )
    return w.FloatSlider(
        value=value,
        min=lo,
        max=hi,
        step=step or (hi - lo) / 100,
        description=description,
        continuous_update=False,
        style=style,
        layout=layout,
        readout_format=".3g",
    )


def toggle(value: bool, description: str):
    """A checkbox (ablation switch)."""
    w = import_ipywidgets()

    return w.Checkbox(value=bool(value), description=description, indent=False)


class Progress:
    """A progress bar for long runs: an ``IntProgress`` and a label (no timings, so saved outputs are stable).

    Panels own one (``panel.progress``), shown in the panel while an action runs, so a run started
    by the Run button shows its progress in the notebook (a tqdm bar in a button callback has no
    cell to print to and ends in JupyterLab's log). ``begin(total)`` sizes it, ``advance(text)``
    moves it by one, ``finish(text)`` fills it. Outside IPython (scripts, tests) it only counts.
    """

    def __init__(self, description: str = "progress"):
        w = import_ipywidgets()

        self.bar = w.IntProgress(value=0, min=0, max=1, description=description, bar_style="info")
        self.label = w.Label(value="")
        self.widget = w.HBox([self.bar, self.label])

    @property
    def value(self) -> int:
        return int(self.bar.value)

    @property
    def total(self) -> int:
        return int(self.bar.max)

    def begin(self, total: int, text: str = "") -> Progress:
        self.bar.max = max(int(total), 1)
        self.bar.value = 0
        self.bar.bar_style = "info"
        self.label.value = text or f"0 / {self.bar.max}"
        self.widget.layout.display = None
        return self

    def advance(self, text: str = "") -> None:
        self.bar.value = min(self.bar.value + 1, self.bar.max)
        self.label.value = f"{self.bar.value} / {self.bar.max}" + (f" · {text}" if text else "")

    def finish(self, text: str = "done") -> None:
        self.bar.value = self.bar.max
        self.bar.bar_style = "success"
        self.label.value = f"{self.bar.max} / {self.bar.max} · {text}"
        if self._handle is not None:  # the output's text form, for viewers without widgets
            self._handle.update(self._bundle(), raw=True)

    _handle: Any = None

    def _bundle(self) -> dict:
        bundle = dict(self.widget._repr_mimebundle_() or {})
        bundle["text/plain"] = f"{self.bar.description}: {self.label.value}"
        return bundle

    def _ipython_display_(self) -> None:
        self._handle = import_ipython().display.display(self._bundle(), raw=True, display_id=True)


class Panel:
    """A headless-runnable widget panel: named controls, a Run button, a status line and an image.

    Args:
        title: heading shown above the controls.
        action: ``action(values) -> result`` with ``values`` the controls' current values by name;
            a package function (the panel adds no logic of its own).
        sliders / toggles / controls: named ipywidgets (sliders, checkboxes, anything else with
            ``.value``: dropdowns, text boxes, multi-selects).
        show: ``show(result) -> str | None`` after each run; a returned string is the status line.
        picture: ``picture(result) -> (H, W, 3) uint8`` for the panel's image widget (live in
            JupyterLab; headless cells display pictures explicitly).
        auto: re-run whenever a control changes (for fast actions, e.g. a Poisson solve); the
            panel then has no Run button. Otherwise the controls take effect when Run is pressed.

    ``panel.run()`` is what the button does; cells call it after setting values in code. Long
    actions report to ``panel.progress`` (a :class:`Progress` shown in the panel while they run).
    """

    def __init__(
        self,
        title: str,
        action: Callable[[dict], Any],
        *,
        sliders: Mapping[str, Any] | None = None,
        toggles: Mapping[str, Any] | None = None,
        controls: Mapping[str, Any] | None = None,
        show: Callable[[Any], str | None] | None = None,
        picture: Callable[[Any], np.ndarray] | None = None,
        auto: bool = False,
        run_label: str = "Run",
    ):
        w = import_ipywidgets()

        self.title = title
        self.action = action
        self.sliders = dict(sliders or {})
        self.toggles = dict(toggles or {})
        self.controls = dict(controls or {})
        names = list(self.sliders) + list(self.toggles) + list(self.controls)
        if len(set(names)) != len(names):
            raise ConfigError(f"panel {title!r}: control names must be unique, got {names}")
        self._show = show
        self._picture = picture
        self.result: Any = None
        self.runs = 0
        self.button = w.Button(description=run_label, button_style="primary")
        self.button.on_click(self._on_click)
        self.progress = Progress(title)
        self.progress.widget.layout.display = "none"
        self.status = w.HTML(value="")
        self.image = w.Image(format="png", layout=w.Layout(max_width="720px"))
        self.image.layout.display = "none"
        hint = (
            "updates when a control is released"
            if auto
            else f"set the controls, then press {run_label} (nothing runs before)"
        )
        children = [w.HTML(f"<b>{title}</b> <i style='color:#666'>({hint})</i>"), *self.sliders.values()]
        if self.toggles:
            children.append(w.HBox(list(self.toggles.values())))
        children += [*self.controls.values()]
        if not auto:
            children.append(self.button)
        children += [self.progress.widget, self.status, self.image]
        self.widget = w.VBox(children)
        self.auto = auto
        self._hold = False
        if auto:
            for ctl in self.all_controls().values():
                ctl.observe(self._on_change, names="value")

    def _on_change(self, _change) -> None:
        if not self._hold:
            self._run_from_widget()

    def _on_click(self, _button) -> None:
        self._run_from_widget()

    def _run_from_widget(self) -> None:
        """A run started by a widget: errors go to the status line (there is no cell to raise into)."""
        try:
            self.run()
        except Exception:  # shown in the status line by run()
            pass

    def hold(self):
        """A context in which control changes do not re-run an auto panel (one run after several changes)."""
        @contextlib.contextmanager
        def held():
            previous, self._hold = self._hold, True
            try:
                yield self
            finally:
                self._hold = previous

        return held()

    def all_controls(self) -> dict[str, Any]:
        return {**self.sliders, **self.toggles, **self.controls}

    def values(self) -> dict[str, Any]:
        """The current value of every control, by name."""
        return {name: ctl.value for name, ctl in self.all_controls().items()}

    def set(self, **values) -> Panel:
        """Set controls by name (``panel.set(lambda_sym=5.0)``); unknown names are an error."""
        controls = self.all_controls()
        unknown = [name for name in values if name not in controls]
        if unknown:
            known = ", ".join(controls)
            raise ConfigError(f"panel {self.title!r} has no control {unknown[0]!r} (has: {known})")
        with self.hold():  # an auto panel runs once after all values are set, not once per value
            for name, value in values.items():
                controls[name].value = value
        if self.auto:
            self.run()
        return self

    def run(self) -> Any:
        """Call the action with the current values; update the status line and image; return the result."""
        self.button.disabled = True
        self.status.value = "running…"
        try:
            self.result = self.action(self.values())
        except Exception as exc:
            self.status.value = f"<span style='color:#b00'>{type(exc).__name__}: {exc}</span>"
            raise
        finally:
            self.button.disabled = False
        self.runs += 1
        text = self._show(self.result) if self._show is not None else None
        self.status.value = f"<pre>{text}</pre>" if text else f"done (run {self.runs})"
        if self._picture is not None:
            self.set_picture(self._picture(self.result))
        return self.result

    def set_picture(self, image: np.ndarray) -> None:
        """Show ``image`` ``(H, W, 3)`` uint8 in the panel's image widget."""
        self.image.value = png_bytes(image)
        self.image.layout.display = None

    def snapshot(self) -> None:
        """Display the panel's current picture as a separate static image."""
        if self.image.value:
            ipd = import_ipython().display
            ipd.display(ipd.Image(data=self.image.value, format="png"))

    def _ipython_display_(self) -> None:
        """The panel's widget; the bundle also carries its current picture as ``image/png``, which
        a viewer without live widgets (GitHub, an untrusted notebook) shows instead."""
        bundle = self.widget._repr_mimebundle_() or {}
        if self.image.value:
            bundle["image/png"] = base64.b64encode(self.image.value).decode("ascii")
        bundle["text/plain"] = repr(self)
        import_ipython().display.display(bundle, raw=True)

    def __repr__(self) -> str:
        vals = ", ".join(
            f"{k}={_cell(v, 3) if isinstance(v, float) else repr(v)}" for k, v in self.values().items()
        )
        return f"Panel({self.title!r}: {vals})"


def png_bytes(image: np.ndarray) -> bytes:
    """PNG encoding of an ``(H, W, 3)`` uint8 image."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image)).save(buf, format="PNG")
    return buf.getvalue()
