"""Reports: ILE/EVD metrics, ArviZ conversion and diagnostics, posterior summaries (HDI, per-state
R-hat/ESS), figures, tables, HTML pages (one Jinja2 template, ``birl/reports/templates``).

Importing this package needs neither torch nor ``birl.domains``; ArviZ is imported when a
conversion or diagnostic first needs it, and figures use ``matplotlib.figure.Figure``
without ``pyplot`` (no display).
"""

from birl.inference.arviz_io import (
    SAMPLE_STATS_NAMES,
    arviz_major_version,
    get_group,
    load_netcdf,
    posterior_reward,
    save_netcdf,
    to_inference_data,
)
from birl.reports.diagnostics import (
    DIAGNOSTIC_COLUMNS,
    DiagnosticsTable,
    diagnostics_table,
    run_diagnostics,
)
from birl.reports.figures import (
    object_rows,
    reward_map_figure,
    trace_plot,
    world_reward_map_figure,
)
from birl.reports.html import (
    COLUMN_LABELS,
    FigureBlock,
    Paragraph,
    Section,
    TableBlock,
    column_label,
    convergence_banner,
    write_html_report,
)
from birl.reports.metrics import (
    Trajectory,
    evd,
    ile,
    ile_of_policy,
    learning_metrics,
    optimal_policy,
    policy_trajectory,
    policy_value,
)
from birl.reports.posterior import (
    hdi_columns,
    state_summary,
    state_table_blocks,
    uncertainty_map_figure,
    worst_states,
)
from birl.reports.tables import (
    format_ile_table,
    ile_summary,
    ile_table,
    mark_unconverged,
    to_csv,
    to_latex,
    to_markdown,
)

__all__ = [
    "COLUMN_LABELS",
    "DIAGNOSTIC_COLUMNS",
    "DiagnosticsTable",
    "SAMPLE_STATS_NAMES",
    "FigureBlock",
    "Paragraph",
    "Section",
    "TableBlock",
    "Trajectory",
    "arviz_major_version",
    "column_label",
    "convergence_banner",
    "diagnostics_table",
    "evd",
    "format_ile_table",
    "get_group",
    "hdi_columns",
    "ile",
    "ile_of_policy",
    "ile_summary",
    "ile_table",
    "mark_unconverged",
    "learning_metrics",
    "load_netcdf",
    "object_rows",
    "optimal_policy",
    "policy_trajectory",
    "policy_value",
    "posterior_reward",
    "reward_map_figure",
    "run_diagnostics",
    "save_netcdf",
    "state_summary",
    "state_table_blocks",
    "to_csv",
    "to_inference_data",
    "to_latex",
    "to_markdown",
    "trace_plot",
    "uncertainty_map_figure",
    "world_reward_map_figure",
    "worst_states",
    "write_html_report",
]
