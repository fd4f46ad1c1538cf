"""Dashboard plots, drawn on the server as SVG with matplotlib, so the browser needs no
JavaScript and nothing comes from a CDN.

Only matplotlib's object API is used (``Figure``, never ``pyplot``), which keeps no global
figure state between the web server's threads; a lock serialises drawing because matplotlib's
font and text caches are not thread-safe. Text stays text in the SVG (``svg.fonttype: none``),
which keeps files small and lets tests read the labels. A plot with no data still renders,
and says so.
"""

from __future__ import annotations

import datetime as dt
import io
import threading
from collections.abc import Mapping, Sequence

import matplotlib
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Annotation
from matplotlib.ticker import MaxNLocator

_LOCK = threading.Lock()
_STYLE = {"svg.fonttype": "none", "svg.hashsalt": "foldloop", "font.size": 9, "axes.spines.top": False,
          "axes.spines.right": False}
SIZE = (7.0, 3.0)  # inches
COLOURS = ("#2f6fde", "#2e8540", "#c77c02", "#8e44ad")
MIN_SLOTS = 6  # so one or two bars are not drawn as wide as the whole plot
# the lines' point labels: above the x axis, and a row higher each for labels that would touch
LABEL_GAP_PT, LABEL_ROW_PT, LABEL_PAD_PX = 3.0, 9.0, 2.0


def _svg(figure: Figure) -> str:
    buffer = io.StringIO()
    figure.savefig(buffer, format="svg", bbox_inches="tight", metadata={"Date": None})
    return buffer.getvalue()


def _draw(draw, title: str) -> str:
    """Make a figure, let ``draw(axes)`` fill it, and return the SVG text."""
    with _LOCK, matplotlib.rc_context(_STYLE):
        figure = Figure(figsize=SIZE)
        axes = figure.add_subplot()
        axes.set_title(title, loc="left", fontweight="bold")
        draw(axes)
        return _svg(figure)


def no_data(title: str, message: str) -> str:
    """An empty plot that says why it is empty."""

    def draw(axes) -> None:
        axes.set_axis_off()
        axes.text(0.5, 0.5, message, ha="center", va="center", color="#667085", transform=axes.transAxes)

    return _draw(draw, title)


def grouped_bars(
    title: str,
    labels: Sequence[str],
    series: Mapping[str, Sequence[float | None]],
    *,
    ylabel: str,
    ylim: tuple[float, float] | None = None,
    notes: Sequence[str] | None = None,
    empty_message: str = "no data yet",
) -> str:
    """Bars per label, one colour per series (a missing value leaves a gap); ``notes`` are
    written under each label (e.g. how many episodes a bar stands for)."""
    if not labels:
        return no_data(title, empty_message)
    for name, values in series.items():
        if len(values) != len(labels):
            raise ValueError(f"series {name!r} has {len(values)} values for {len(labels)} labels")
    width = 0.8 / max(len(series), 1)

    def draw(axes) -> None:
        for offset, ((name, values), colour) in enumerate(zip(series.items(), COLOURS)):
            xs = [i + (offset - (len(series) - 1) / 2) * width for i in range(len(labels))]
            kept = [(x, v) for x, v in zip(xs, values) if v is not None]
            axes.bar([x for x, _ in kept], [v for _, v in kept], width=width, color=colour, label=name)
        axes.set_xticks(range(len(labels)))
        axes.set_xlim(-0.6, max(len(labels), MIN_SLOTS) - 0.4)
        axes.set_xticklabels([f"{label}\n{note}" for label, note in zip(labels, notes)] if notes else labels)
        axes.set_ylabel(ylabel)
        if ylim:
            axes.set_ylim(*ylim)
        else:
            axes.yaxis.set_major_locator(MaxNLocator(integer=True))
        if len(series) > 1:
            axes.legend(frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))

    return _draw(draw, title)


def hourly_counts(title: str, hours: Sequence[dt.datetime], counts: Sequence[int], *, empty_message: str) -> str:
    """Bars of a count per hour (``hours`` are the bins' starts, UTC)."""
    if len(hours) != len(counts):
        raise ValueError(f"{len(hours)} hours for {len(counts)} counts")
    if not any(counts):
        return no_data(title, empty_message)

    def draw(axes) -> None:
        axes.bar(range(len(hours)), counts, width=0.9, color=COLOURS[0])
        step = max(1, len(hours) // 12)
        axes.set_xticks(range(0, len(hours), step))
        axes.set_xticklabels([hour.strftime("%d %H:00") for hour in hours[::step]], rotation=30, ha="right")
        axes.yaxis.set_major_locator(MaxNLocator(integer=True))
        axes.set_ylabel("annotations")
        axes.set_xlabel("hour (UTC)")

    return _draw(draw, title)


def lines(
    title: str,
    xs: Sequence[float],
    series: Mapping[str, Sequence[float | None]],
    *,
    xlabel: str,
    ylabel: str,
    point_labels: Sequence[str] | None = None,
    log_y: bool = False,
    ylim: tuple[float, float] | None = None,
    empty_message: str = "no data yet",
) -> str:
    """One line with markers per series over ``xs`` (joining the points that have a value);
    ``point_labels`` (e.g. checkpoint versions) are written above the x axis at each x."""
    if not xs or not any(v is not None for values in series.values() for v in values):
        return no_data(title, empty_message)
    for name, values in series.items():
        if len(values) != len(xs):
            raise ValueError(f"series {name!r} has {len(values)} values for {len(xs)} x values")
    colours = [*COLOURS, "#d64545", "#1b998b", "#5c5c5c", "#e377c2"]

    def draw(axes) -> None:
        for (name, values), colour in zip(series.items(), colours):
            kept = [(x, v) for x, v in zip(xs, values) if v is not None]
            axes.plot([x for x, _ in kept], [v for _, v in kept], marker="o", color=colour, label=name)
        if log_y:
            axes.set_yscale("log")
        if ylim:
            axes.set_ylim(*ylim)
        texts = [axes.annotate(label, (x, 0), xycoords=("data", "axes fraction"), xytext=(0, LABEL_GAP_PT),
                               textcoords="offset points", ha="center", fontsize=7, color="#667085")
                 for x, label in zip(xs, point_labels or ())]
        axes.xaxis.set_major_locator(MaxNLocator(integer=True))  # counts: no -0.04 annotations
        if len(set(xs)) == 1:
            axes.set_xlim(max(xs[0] - 1, -0.5), xs[0] + 1)
        axes.set_xlabel(xlabel)
        axes.set_ylabel(ylabel)
        axes.legend(frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
        _stack_apart(texts)

    return _draw(draw, title)


def _stack_apart(texts: Sequence[Annotation]) -> None:
    """Lift labels that would print over each other (checkpoints trained on nearly the same
    number of annotations sit at nearly the same x) into rows: each label, left to right, takes
    the lowest row where it clears every label already in that row. Extents are measured as
    drawn, at the figure's final limits (the caller has set them)."""
    if not texts:
        return
    figure = texts[0].figure
    renderer = FigureCanvasAgg(figure).get_renderer()
    figure.draw(renderer)  # settles the autoscaled limits the labels' positions depend on
    rows: list[list[tuple[float, float]]] = []  # per row, the (left, right) pixels taken
    for text in sorted(texts, key=lambda t: t.get_window_extent(renderer).x0):
        extent = text.get_window_extent(renderer)
        span = (extent.x0 - LABEL_PAD_PX, extent.x1 + LABEL_PAD_PX)
        row = next((r for r, taken in enumerate(rows) if all(span[1] <= a or span[0] >= b for a, b in taken)), len(rows))
        if row == len(rows):
            rows.append([])
        rows[row].append(span)
        text.xyann = (0, LABEL_GAP_PT + row * LABEL_ROW_PT)
