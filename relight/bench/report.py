"""Old home of `relight.report` (machine header, result files, plots), kept so that imports on
other branches resolve; new code imports `relight.report`."""

from relight.report import machine, machine_line, plot_panels, write_results  # noqa: F401
