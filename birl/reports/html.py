"""One static HTML index per run: a convergence banner, headings, paragraphs, tables, figures
and a list of the run's files, rendered through one Jinja2 template.

The page has no external assets: figures are written as PNG files next to ``index.html``
and linked relatively, tables are inline HTML with a CSV copy beside them, and the style is
inline CSS. The folder can be copied or archived as a whole. The template and its style
sheet ship with the package (``birl/reports/templates``); every report of birl — the demo,
Table 6.1, the car-following and highway-merge fits — goes through
:func:`write_html_report`.
"""

from __future__ import annotations

import math
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path, PurePosixPath

import numpy as np
import pandas as pd
from matplotlib.figure import Figure as MplFigure

from birl.reports.tables import _ile_caption, _is_ile_table, format_ile_table, to_csv

__all__ = [
    "COLUMN_LABELS",
    "FigureBlock",
    "Paragraph",
    "Section",
    "TableBlock",
    "column_label",
    "convergence_banner",
    "write_html_report",
]

#: Resolution of the PNG files written for matplotlib figures.
FIGURE_DPI = 110

COLUMN_LABELS = {
    "ile_p1": "ILE (p = 1)",
    "ile_p2": "ILE (p = 2)",
    "ile_inf": "ILE (p = ∞)",
    "evd": "EVD",
    "chains": "chains",
    "draws": "draws per chain",
    "states": "states",
    "rhat_max": "worst R-hat",
    "rhat_median": "median R-hat",
    "ess_bulk_min": "min bulk ESS",
    "ess_bulk_median": "median bulk ESS",
    "ess_tail_min": "min tail ESS",
    "ess_tail_median": "median tail ESS",
    "acceptance_rate": "mean acceptance probability",
    "accepted_fraction": "accepted share",
    "solver_calls": "solver calls",
    "solver_calls_per_1000": "solver calls per 1,000 draws",
    "r_hat": "R-hat",
    "ess_bulk": "bulk ESS",
    "ess_tail": "tail ESS",
    "wall_time": "wall time (s)",
    "wall_s": "wall time (s)",
    "cpu_time": "CPU time (s)",
    "wilcoxon p": "Wilcoxon p",
}
"""Raw column names → the headers shown in the HTML tables (the CSV copies keep the raw
names). A name ``"<raw> <suffix>"`` (e.g. ``"rhat_max (median)"``) gets the label of its
first word and keeps the suffix."""

_CONVERGENCE_KEYS = ("converged", "rhat_max", "ess_bulk_min", "rhat_threshold", "ess_threshold")


@dataclass(frozen=True)
class Paragraph:
    """A paragraph of plain text (HTML-escaped)."""

    text: str


@dataclass(frozen=True)
class TableBlock:
    """A table with an optional caption; ``name`` is the stem of its CSV copy.

    ``index``: show the row labels (default: unless they are a plain ``0..n-1`` range or the
    single placeholder label ``"run"`` of a one-run :func:`birl.reports.diagnostics_table`).
    """

    frame: pd.DataFrame
    caption: str | None = None
    name: str | None = None
    index: bool | None = None


@dataclass(frozen=True)
class FigureBlock:
    """A figure (a matplotlib ``Figure`` or an existing image file) with a caption.

    The caption is also the image's ``alt`` text; say what is shown and how it was computed.
    """

    figure: object
    caption: str | None = None
    name: str | None = None


@dataclass(frozen=True)
class Section:
    """A heading and its blocks (``str`` → paragraph, ``DataFrame`` → table,
    ``matplotlib.figure.Figure`` or image path → figure, or the block types above)."""

    title: str
    blocks: Sequence = ()


# --------------------------------------------------------------------------- helpers
def _slug(text: str, used: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "-", str(text).lower()).strip("-") or "item"
    slug, i = base, 2
    while slug in used:
        slug, i = f"{base}-{i}", i + 1
    used.add(slug)
    return slug


def _as_block(item):
    if isinstance(item, Paragraph | TableBlock | FigureBlock):
        return item
    if isinstance(item, str):
        return Paragraph(item)
    if isinstance(item, pd.DataFrame):
        return TableBlock(item)
    if isinstance(item, MplFigure | os.PathLike):
        return FigureBlock(item)
    raise TypeError(
        "a report block must be a str, a pandas DataFrame, a matplotlib Figure, an image "
        f"path (pathlib.Path) or a Paragraph/TableBlock/FigureBlock; got {type(item).__name__}"
    )


def _as_sections(sections) -> list[Section]:
    if isinstance(sections, Mapping):
        sections = list(sections.items())
    out = []
    for sec in sections:
        if isinstance(sec, Section):
            out.append(sec)
        elif isinstance(sec, tuple) and len(sec) == 2 and isinstance(sec[0], str):
            blocks = sec[1]
            if not isinstance(blocks, list | tuple):
                blocks = [blocks]
            out.append(Section(sec[0], tuple(blocks)))
        else:
            raise TypeError(
                "sections must be Section objects, (title, blocks) pairs or a mapping "
                f"title → blocks; got {sec!r}"
            )
    return out


def column_label(name) -> str:
    """The header shown for a raw column name: :data:`COLUMN_LABELS`, else a ``snake_case``
    name spelled out with its unit (``rmse_gap_m`` → ``RMSE gap (m)``); others unchanged.

    >>> column_label("ile_p1"), column_label("rhat_max (worst)"), column_label("method")
    ('ILE (p = 1)', 'worst R-hat (worst)', 'method')
    >>> column_label("mean_rmse_speed_mps"), column_label("scenario_id")
    ('mean RMSE speed (m/s)', 'scenario')
    """
    if not isinstance(name, str):
        return name
    if name in COLUMN_LABELS:
        return COLUMN_LABELS[name]
    hdi = re.fullmatch(r"hdi_([0-9.]+)%", name)
    if hdi:
        return f"HDI {hdi.group(1)}%"
    head, sep, rest = name.partition(" ")
    if sep and head in COLUMN_LABELS:
        return f"{COLUMN_LABELS[head]} {rest}"
    if re.fullmatch(r"[a-z][a-z0-9]*(_[a-z0-9]+)+", name):
        return _humanise(name)
    return name


_WORDS = {"rmse": "RMSE", "idm": "IDM", "bc": "BC", "ess": "ESS", "rhat": "R-hat",
          "ile": "ILE", "evd": "EVD", "cpu": "CPU", "wilcoxon": "Wilcoxon", "mh": "MH"}  # fmt: skip
_UNITS = {"ft": "ft", "m": "m", "mps": "m/s", "s": "s", "ms": "ms", "kmh": "km/h", "mph": "mph"}


def _humanise(name: str) -> str:
    """``snake_case_unit`` → ``"snake case (unit)"`` (``rmse_gap_m`` → ``"RMSE gap (m)"``);
    a trailing ``id`` is dropped (``scenario_id`` → ``"scenario"``)."""
    words = name.split("_")
    unit = ""
    if len(words) > 1 and words[-1] in _UNITS:
        unit = f" ({_UNITS[words.pop()]})"
    elif len(words) > 1 and words[-1] == "id":
        words.pop()
    return " ".join(_WORDS.get(w, w) for w in words) + unit


def _relabel(index: pd.Index) -> pd.Index:
    if isinstance(index, pd.MultiIndex):
        return index.set_levels(
            [level.map(column_label) for level in index.levels], verify_integrity=False
        ).set_names([column_label(n) for n in index.names])
    return index.map(column_label).rename(column_label(index.name))


def _placeholder_index(frame: pd.DataFrame) -> bool:
    index = frame.index
    if isinstance(index, pd.RangeIndex) and index.name is None:
        return True
    return index.name == "run" and list(index) == ["run"]


def _table_html(frame: pd.DataFrame, index: bool | None = None) -> str:
    if _is_ile_table(frame):
        frame = format_ile_table(frame)
    show_index = not _placeholder_index(frame) if index is None else bool(index)
    shown = frame.copy()
    if show_index and not isinstance(shown.columns, pd.MultiIndex):
        # The row labels as the first column: one header row, not a row of index names.
        shown.columns.name = None
        if shown.index.nlevels == 1 and shown.index.name is None:
            shown.index.name = ""
        shown = shown.reset_index()
        show_index = False
    shown.columns = _relabel(shown.columns)
    shown.index = _relabel(shown.index)
    return shown.to_html(
        border=0,
        index=show_index,
        na_rep="–",
        float_format=lambda v: f"{v:.4g}",
        escape=True,
    )


def _caption_alt(caption: str | None, stem: str) -> str:
    if caption:
        return caption
    return "Figure: " + stem.replace("-", " ").replace("_", " ")


def _number(value, key: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(
            f"convergence[{key!r}] must be a number; got {type(value).__name__} {value!r}"
        ) from None


def convergence_banner(convergence) -> dict | None:
    """The banner of :func:`write_html_report` for a convergence verdict, or ``None``.

    Parameters
    ----------
    convergence : None, Mapping, ConvergenceSummary or ConvergedRun
        A mapping with keys ``converged`` (bool), ``rhat_max``, ``ess_bulk_min``,
        ``rhat_threshold``, ``ess_threshold`` (numbers) and optionally ``detail`` (a
        sentence shown under the verdict); or an object with those attributes (a
        :class:`birl.inference.ConvergenceSummary`) or with a ``summary`` attribute that has
        them (a :class:`birl.experiments.ConvergedRun`).

    Returns
    -------
    dict or None
        ``state`` (``"ok"`` or ``"bad"``), ``converged``, ``headline``, ``text``, ``detail``.
        The state is ``"bad"`` when ``converged`` is false or a number is missing (NaN).

    Examples
    --------
    >>> b = convergence_banner({"converged": False, "rhat_max": 1.2, "ess_bulk_min": 50,
    ...                         "rhat_threshold": 1.05, "ess_threshold": 400})
    >>> b["state"], b["headline"]
    ('bad', 'NOT CONVERGED:')
    """
    if convergence is None:
        return None
    if isinstance(convergence, Mapping):
        values = dict(convergence)
    else:
        source = convergence
        if not hasattr(source, "rhat_max") and hasattr(source, "summary"):
            source = source.summary
        values = {k: getattr(source, k) for k in _CONVERGENCE_KEYS if hasattr(source, k)}
        if len(values) < len(_CONVERGENCE_KEYS):
            raise TypeError(
                "convergence must be None, a mapping with keys "
                f"{', '.join(_CONVERGENCE_KEYS)} (and optionally detail), a "
                f"ConvergenceSummary or a ConvergedRun; got {type(convergence).__name__}"
            )
    missing = [k for k in _CONVERGENCE_KEYS if k not in values]
    if missing:
        raise ValueError(
            f"convergence is missing the key(s) {', '.join(missing)}; got keys "
            f"{', '.join(map(str, values)) or 'none'}, expected {', '.join(_CONVERGENCE_KEYS)} "
            "and optionally detail"
        )
    unknown = sorted(set(map(str, values)) - {*_CONVERGENCE_KEYS, "detail"})
    if unknown:
        raise ValueError(
            f"convergence has unknown key(s) {', '.join(unknown)}; expected "
            f"{', '.join(_CONVERGENCE_KEYS)} and optionally detail"
        )
    converged = values["converged"]
    if not isinstance(converged, bool | np.bool_):
        raise TypeError(
            f"convergence['converged'] must be a bool; got {type(converged).__name__} {converged!r}"
        )
    rhat, ess = (
        _number(values["rhat_max"], "rhat_max"),
        _number(values["ess_bulk_min"], "ess_bulk_min"),
    )
    rhat_t = _number(values["rhat_threshold"], "rhat_threshold")
    ess_t = _number(values["ess_threshold"], "ess_threshold")
    ok = bool(converged) and math.isfinite(rhat) and math.isfinite(ess)
    rhat_text = f"{rhat:.3f}" if math.isfinite(rhat) else "not available"
    ess_text = f"{ess:.0f}" if math.isfinite(ess) else "not available"
    text = (
        f"worst R-hat {rhat_text} (threshold ≤ {rhat_t:g}), minimum bulk ESS {ess_text} "
        f"(threshold ≥ {ess_t:g})."
    )
    if not ok:
        text += " The estimates below do not come from a converged posterior."
    detail = values.get("detail")
    return {
        "state": "ok" if ok else "bad",
        "converged": ok,
        "headline": "Converged:" if ok else "NOT CONVERGED:",
        "text": text,
        "detail": None if detail is None else str(detail),
    }


def _links(links, out: Path | None) -> list[dict]:
    if links is None:
        return []
    if isinstance(links, str | Mapping) or not isinstance(links, Sequence):
        raise TypeError(
            f"links must be a sequence of (label, relative_path) pairs; got {type(links).__name__}"
        )
    rows = []
    for item in links:
        if not (isinstance(item, tuple | list) and len(item) == 2):
            raise TypeError(f"each link must be a (label, relative_path) pair; got {item!r}")
        label, target = item
        rel = (
            PurePosixPath(Path(target).as_posix())
            if isinstance(target, str | os.PathLike)
            else None
        )
        if rel is None or rel.is_absolute() or ".." in rel.parts or ":" in str(rel):
            raise ValueError(
                f"link {label!r} must point to a file inside the report folder by a relative "
                f"path; got {target!r}"
            )
        if out is not None and not (out / rel).exists():
            raise ValueError(
                f"link {label!r} points to {str(rel)!r}, which does not exist in {str(out)!r}; "
                "write the file before the report"
            )
        rows.append({"label": str(label), "href": rel.as_posix()})
    return rows


@cache
def _environment():
    import jinja2

    return jinja2.Environment(
        loader=jinja2.PackageLoader("birl.reports", "templates"),
        autoescape=True,
        trim_blocks=True,
        lstrip_blocks=True,
        undefined=jinja2.StrictUndefined,
    )


def _css() -> str:
    from importlib.resources import files

    return files("birl.reports").joinpath("templates", "report.css").read_text("utf-8")


# --------------------------------------------------------------------------- the page
def write_html_report(
    out_dir,
    *,
    title: str,
    sections,
    intro: str | None = None,
    convergence=None,
    links=None,
) -> str:
    """Write ``out_dir/index.html`` with its figures (PNG) and tables (CSV) beside it.

    Parameters
    ----------
    out_dir : str or PathLike
        Folder of the report (created if needed).
    title : str
        Page title and top heading.
    sections : sequence of Section or (title, blocks) pairs, or a mapping title → blocks
        Each block is a ``str`` (a paragraph), a ``DataFrame`` (a table; an ILE table is
        shown as ``mean ± half-width``; known raw column names get readable headers,
        :data:`COLUMN_LABELS`), a matplotlib ``Figure`` (saved as PNG) or a
        ``pathlib.Path`` to an image (copied next to the page unless already inside
        ``out_dir``), or a :class:`Paragraph`, :class:`TableBlock`, :class:`FigureBlock`.
    intro : str, optional
        A paragraph under the title.
    convergence : Mapping, optional
        The chains' verdict, shown as a green or red banner at the top (see
        :func:`convergence_banner`): keys ``converged``, ``rhat_max``, ``ess_bulk_min``,
        ``rhat_threshold``, ``ess_threshold`` and optionally ``detail``. A
        ``ConvergenceSummary`` or ``ConvergedRun`` is accepted too. ``None``: no banner.
    links : sequence of (label, relative_path), optional
        Files of the run listed under "Files" (the NetCDF posterior, the CSVs); each path is
        relative to ``out_dir`` and must exist once the tables are written (the CSV copy of
        a table named ``"x"`` is ``"x.csv"``).

    Returns
    -------
    str
        The path of ``index.html``.

    Examples
    --------
    >>> import tempfile, pandas as pd
    >>> out = tempfile.mkdtemp()
    >>> page = write_html_report(out, title="Run", sections={"Table": [pd.DataFrame({"a": [1]})]})
    >>> page.endswith("index.html")
    True
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    secs = _as_sections(sections)
    banner = convergence_banner(convergence)
    _links(links, None)  # the form now; the files once the tables are written
    used: set[str] = {"index", "convergence"}
    files_anchor = _slug("files", used)
    rendered = []
    fig_count = table_count = 0
    for sec in secs:
        blocks = []
        anchor = _slug(sec.title, used)
        for item in sec.blocks:
            block = _as_block(item)
            if isinstance(block, Paragraph):
                blocks.append({"kind": "paragraph", "text": block.text})
            elif isinstance(block, TableBlock):
                table_count += 1
                stem = _slug(block.name or f"table-{table_count}", used)
                to_csv(block.frame, out / f"{stem}.csv")
                caption = block.caption
                if caption is None and _is_ile_table(block.frame):
                    caption = _ile_caption(block.frame) + "."
                blocks.append(
                    {
                        "kind": "table",
                        "html": _table_html(block.frame, block.index),
                        "caption": caption,
                        "csv": f"{stem}.csv",
                    }
                )
            else:
                fig_count += 1
                fig = block.figure
                if isinstance(fig, MplFigure):
                    stem = _slug(block.name or f"figure-{fig_count}", used)
                    fname = f"{stem}.png"
                    fig.savefig(out / fname, dpi=FIGURE_DPI, bbox_inches="tight")
                else:
                    src = Path(fig)
                    if not src.is_file():
                        raise ValueError(f"figure file {str(src)!r} does not exist")
                    stem = src.stem
                    try:
                        fname = src.resolve().relative_to(out.resolve()).as_posix()
                    except ValueError:
                        fname = f"{_slug(block.name or src.stem, used)}{src.suffix}"
                        shutil.copyfile(src, out / fname)
                blocks.append(
                    {
                        "kind": "figure",
                        "src": fname,
                        "alt": _caption_alt(block.caption, stem),
                        "caption": block.caption,
                    }
                )
        rendered.append({"title": sec.title, "anchor": anchor, "blocks": blocks})
    files = _links(links, out)
    nav = [{"title": s["title"], "anchor": s["anchor"]} for s in rendered]
    if files:
        nav.append({"title": "Files", "anchor": files_anchor})
    from birl import __version__

    page_html = (
        _environment()
        .get_template("report.html.j2")
        .render(
            title=title,
            intro=intro,
            banner=banner,
            sections=rendered,
            nav=nav,
            links=files,
            files_anchor=files_anchor,
            css=_css(),
            version=__version__,
        )
    )
    page = out / "index.html"
    page.write_text(page_html, encoding="utf-8")
    return str(page)
