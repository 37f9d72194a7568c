"""``python -m stlfleet …`` is the ``stlfleet`` command."""

from stlfleet.cli import main

main()
