"""ILE tables (settings × methods, mean ± 95% t-interval) and plain-text table writers.

:func:`ile_table` turns a long results frame — one row per (setting, method, trial) with
metric columns such as ``ile_p1``, ``ile_p2``, ``evd`` — into a numeric table indexed by
setting with columns ``(method, stat)``, stat in ``mean``, ``half_width``, ``std``, ``n``.
The interval is Student's t over the trials:

    mean ± t_{1−(1−c)/2, n−1} · s / √n        (c the confidence, s the sample std)

:func:`to_markdown`, :func:`to_latex` and :func:`to_csv` write any ``DataFrame``; given an
ILE table they write its cells as ``mean ± half_width`` and state the metric, the interval
and the number of trials. They need neither ``tabulate`` nor ``jinja2``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats

__all__ = [
    "format_ile_table",
    "ile_summary",
    "ile_table",
    "mark_unconverged",
    "to_csv",
    "to_latex",
    "to_markdown",
]

_METRIC_LABELS = {
    "ile_p1": "ILE, p = 1",
    "ile_p2": "ILE, p = 2",
    "ile_inf": "ILE, p = ∞",
    "evd": "EVD",
}
_KIND = "birl.ile_table"


def _check_results(results, metric: str) -> pd.DataFrame:
    if not isinstance(results, pd.DataFrame):
        raise TypeError(f"results must be a pandas DataFrame; got {type(results).__name__}")
    need = ["setting", "method", metric]
    missing = [c for c in need if c not in results.columns]
    if missing:
        raise ValueError(
            f"results is missing column(s) {missing}; expected columns setting, method, trial "
            f"and the metric; got {list(results.columns)}"
        )
    return results


def _order(values: pd.Series, given: Sequence | None, name: str) -> list:
    present = list(pd.unique(values))
    if given is None:
        return present
    unknown = [v for v in given if v not in present]
    if unknown:
        raise ValueError(f"{name} {unknown} not in the results; present: {present}")
    return list(given)


def ile_summary(results: pd.DataFrame, *, metric: str = "ile_p1", confidence: float = 0.95):
    """Long summary: one row per (setting, method) with n, mean, std, half_width, lower, upper.

    ``half_width`` is the t-interval half width at ``confidence`` (NaN for a single trial).
    Rows whose metric is NaN (failed trials) are left out of the statistics.
    """
    results = _check_results(results, metric)
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence}")
    rows = []
    for (setting, method), group in results.groupby(["setting", "method"], sort=False):
        x = np.asarray(group[metric], dtype=float)
        x = x[np.isfinite(x)]
        n = int(x.size)
        mean = float(x.mean()) if n else math.nan
        std = float(x.std(ddof=1)) if n > 1 else math.nan
        if n > 1:
            half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1) * std / math.sqrt(n))
        else:
            half = math.nan
        rows.append(
            dict(
                setting=setting,
                method=method,
                n=n,
                mean=mean,
                std=std,
                half_width=half,
                lower=mean - half,
                upper=mean + half,
            )
        )
    out = pd.DataFrame(
        rows, columns=["setting", "method", "n", "mean", "std", "half_width", "lower", "upper"]
    )
    out.attrs.update(metric=metric, confidence=float(confidence))
    return out


def ile_table(
    results: pd.DataFrame,
    *,
    metric: str = "ile_p1",
    confidence: float = 0.95,
    settings: Sequence | None = None,
    methods: Sequence | None = None,
) -> pd.DataFrame:
    """Settings × methods table of ``metric``: mean and t-interval half width over trials.

    Parameters
    ----------
    results : pandas.DataFrame
        Long results with columns ``setting``, ``method``, (``trial``,) and ``metric``.
    metric : str, default "ile_p1"
        The column summarised (``ile_p1``, ``ile_p2``, ``evd``, ...).
    confidence : float, default 0.95
        Confidence of the t-interval over trials.
    settings, methods : sequence, optional
        Row and column order (default: order of first appearance).

    Returns
    -------
    pandas.DataFrame
        Index ``setting``; columns a MultiIndex ``(method, stat)`` with stat in ``mean``,
        ``half_width``, ``std``, ``n``. ``attrs`` records the metric and confidence, which
        :func:`to_markdown` / :func:`to_latex` / :func:`to_csv` print.

    Examples
    --------
    >>> import pandas as pd
    >>> results = pd.DataFrame({"setting": [1, 1, 1, 1], "method": ["a", "a", "b", "b"],
    ...                         "trial": [0, 1, 0, 1], "ile_p1": [1.0, 3.0, 0.5, 0.5]})
    >>> table = ile_table(results)
    >>> float(table.loc[1, ("a", "mean")]), float(table.loc[1, ("b", "half_width")])
    (2.0, 0.0)
    >>> print(to_markdown(table).splitlines()[2])
    | 1 | 2.000 ± 12.706 | 0.500 ± 0.000 |
    """
    summary = ile_summary(results, metric=metric, confidence=confidence)
    setting_order = _order(results["setting"], settings, "settings")
    method_order = _order(results["method"], methods, "methods")
    stats_order = ["mean", "half_width", "std", "n"]
    wide = summary.set_index(["setting", "method"])[stats_order].unstack("method")
    wide = wide.swaplevel(0, 1, axis=1)
    cols = pd.MultiIndex.from_product([method_order, stats_order], names=["method", "stat"])
    table = wide.reindex(index=setting_order, columns=cols)
    table.index.name = "setting"
    table.attrs.update(kind=_KIND, metric=metric, confidence=float(confidence))
    return table


def _is_ile_table(frame) -> bool:
    return isinstance(frame, pd.DataFrame) and frame.attrs.get("kind") == _KIND


def _fmt(value, digits: int) -> str:
    if isinstance(value, float | np.floating):
        if not np.isfinite(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


def format_ile_table(table: pd.DataFrame, *, digits: int = 3) -> pd.DataFrame:
    """String cells ``"mean ± half_width"`` of an :func:`ile_table` (index setting, columns
    method)."""
    if not _is_ile_table(table):
        raise TypeError("format_ile_table expects the result of ile_table()")
    methods = list(dict.fromkeys(table.columns.get_level_values("method")))
    out = pd.DataFrame(index=table.index, columns=methods, dtype=object)
    for m in methods:
        for s in table.index:
            mean, half = table.loc[s, (m, "mean")], table.loc[s, (m, "half_width")]
            if not np.isfinite(mean):
                out.loc[s, m] = "–"
            elif not np.isfinite(half):
                out.loc[s, m] = _fmt(float(mean), digits)
            else:
                out.loc[s, m] = f"{float(mean):.{digits}f} ± {float(half):.{digits}f}"
            if (s, m) in table.attrs.get("unconverged", {}) and out.loc[s, m] != "–":
                out.loc[s, m] += " †"
    out.columns.name = "method"
    return out


def mark_unconverged(table: pd.DataFrame, shares: dict, *, minimum: float = 0.95):
    """Mark the cells of an :func:`ile_table` built from trials that did not all converge.

    ``shares`` maps ``(setting, method)`` to the share of that cell's trials whose chains met
    the R-hat/ESS thresholds; every cell below ``minimum`` gets a ``†`` in Markdown/LaTeX
    and the caption says what it means. Returns the table (its ``attrs`` updated).
    """
    if not _is_ile_table(table):
        raise TypeError("mark_unconverged expects the result of ile_table()")
    bad = {k: float(v) for k, v in shares.items() if np.isfinite(v) and v < minimum}
    table.attrs["unconverged"] = bad
    table.attrs["converged_minimum"] = float(minimum)
    return table


def _ile_caption(table: pd.DataFrame) -> str:
    metric = table.attrs.get("metric", "")
    conf = table.attrs.get("confidence", 0.95)
    ns = table.xs("n", axis=1, level="stat").to_numpy(dtype=float).ravel()
    ns = ns[np.isfinite(ns)].astype(int)
    trials = (
        (f"{ns.min()}" if ns.size and ns.min() == ns.max() else f"{ns.min()}–{ns.max()}")
        if ns.size
        else "0"
    )
    label = _METRIC_LABELS.get(metric, metric)
    text = f"{label}: mean ± {100 * conf:g}% Student-t interval half-width over {trials} trials"
    if table.attrs.get("unconverged"):
        share = 100 * table.attrs.get("converged_minimum", 0.95)
        text += (
            f"; † marks a cell where fewer than {share:g}% of the trials' chains converged "
            "(worst R-hat and minimum bulk ESS against the method's thresholds): not a "
            "converged posterior"
        )
    return text


def _cells(frame: pd.DataFrame, digits: int, index: bool):
    """Header row and body rows of strings (MultiIndex columns joined with ' / ')."""
    cols = [
        " / ".join(str(p) for p in c) if isinstance(c, tuple) else str(c) for c in frame.columns
    ]
    names = [n for n in frame.index.names]
    idx_head = [str(n) if n is not None else "" for n in names]
    header = (idx_head if index else []) + cols
    body = []
    for key, row in zip(frame.index, frame.itertuples(index=False)):
        keys = list(key) if isinstance(key, tuple) else [key]
        body.append(([str(k) for k in keys] if index else []) + [_fmt(v, digits) for v in row])
    return header, body


def to_markdown(frame: pd.DataFrame, *, digits: int = 3, index: bool = True) -> str:
    """A GitHub-flavoured Markdown table of ``frame`` (floats with ``digits`` decimals).

    An :func:`ile_table` is written as ``mean ± half_width`` cells followed by a line that
    states the metric and the interval.
    """
    if not isinstance(frame, pd.DataFrame):
        raise TypeError(f"expected a pandas DataFrame; got {type(frame).__name__}")
    note = None
    if _is_ile_table(frame):
        note = _ile_caption(frame)
        frame = format_ile_table(frame, digits=digits)
    header, body = _cells(frame, digits, index)
    esc = lambda s: s.replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(esc(h) for h in header) + " |"]
    lines.append("| " + " | ".join("---" for _ in header) + " |")
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in body]
    if note:
        lines += ["", note + "."]
    return "\n".join(lines) + "\n"


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "±": r"$\pm$",
    "–": "--",
    "∞": r"$\infty$",
}


def _latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def to_latex(
    frame: pd.DataFrame,
    *,
    digits: int = 3,
    index: bool = True,
    caption: str | None = None,
    label: str | None = None,
) -> str:
    """A LaTeX ``table`` (booktabs rules) of ``frame``.

    An :func:`ile_table` gets ``mean $\\pm$ half-width`` cells and, unless ``caption`` is
    given, a caption stating the metric and the interval.
    """
    if not isinstance(frame, pd.DataFrame):
        raise TypeError(f"expected a pandas DataFrame; got {type(frame).__name__}")
    if _is_ile_table(frame):
        caption = caption if caption is not None else _ile_caption(frame)
        frame = format_ile_table(frame, digits=digits)
    header, body = _cells(frame, digits, index)
    n_idx = frame.index.nlevels if index else 0
    align = "l" * n_idx + "r" * (len(header) - n_idx)
    lines = [r"\begin{table}[ht]", r"\centering", rf"\begin{{tabular}}{{{align}}}", r"\toprule"]
    lines.append(" & ".join(_latex_escape(h) for h in header) + r" \\")
    lines.append(r"\midrule")
    lines += [" & ".join(_latex_escape(c) for c in row) + r" \\" for row in body]
    lines += [r"\bottomrule", r"\end{tabular}"]
    if caption:
        lines.append(rf"\caption{{{_latex_escape(caption)}}}")
    if label:
        lines.append(rf"\label{{{label}}}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


def to_csv(frame: pd.DataFrame, path) -> str:
    """Write ``frame`` as CSV; returns the path.

    An :func:`ile_table` is written in long numeric form, one row per (setting, method):
    ``setting, method, metric, confidence, n, mean, std, half_width, lower, upper``.
    """
    if not isinstance(frame, pd.DataFrame):
        raise TypeError(f"expected a pandas DataFrame; got {type(frame).__name__}")
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    if _is_ile_table(frame):
        long = frame.stack("method", future_stack=True).reset_index()
        long.columns.name = None
        long.insert(2, "metric", frame.attrs.get("metric"))
        long.insert(3, "confidence", frame.attrs.get("confidence"))
        long["lower"] = long["mean"] - long["half_width"]
        long["upper"] = long["mean"] + long["half_width"]
        cols = [
            "setting",
            "method",
            "metric",
            "confidence",
            "n",
            "mean",
            "std",
            "half_width",
            "lower",
            "upper",
        ]
        long[cols].to_csv(path, index=False)
    else:
        frame.to_csv(path)
    return path
