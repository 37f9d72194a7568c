"""The run recorder, now :mod:`runlog.write`; kept as a name for the modules that still import
it from here."""

from stlfleet.runlog.write import RunRecorder

__all__ = ["RunRecorder"]
