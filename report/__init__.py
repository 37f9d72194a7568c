"""``stlfleet report DIR``: a Markdown report and PNG plots of a finished run's artefacts.

By job: :mod:`report.run` (the run as read by :mod:`runlog.read`, checked against its
scenario), :mod:`report.analysis` (what is derived from it), :mod:`report.markdown`
(``report.md``), :mod:`report.plots` (the figures), :mod:`report.files` (atomic writing),
:mod:`report.console` (the short version printed) and :mod:`report.build` (the entry points
:func:`build_report` and :func:`report_main`).
"""

from stlfleet.report.build import ReportResult, build_report, report_main
from stlfleet.report.run import ReportError, RunData, load_run

__all__ = [
    "ReportError",
    "ReportResult",
    "RunData",
    "build_report",
    "load_run",
    "report_main",
]
