"""``stlfleet report DIR``: a Markdown report and PNG plots of a finished run's artefacts.

See :mod:`report.build` for the entry points (:func:`report_main`, :func:`build_report`,
:func:`load_run`) and :mod:`report.plots` for the figures.
"""

from stlfleet.report.build import (
    ReportError,
    ReportResult,
    RunData,
    build_report,
    load_run,
    report_main,
)

__all__ = [
    "ReportError",
    "ReportResult",
    "RunData",
    "build_report",
    "load_run",
    "report_main",
]
