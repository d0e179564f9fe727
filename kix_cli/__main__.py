"""``python -m kix_cli`` is the ``kix`` command."""

from kix_cli.cli import main

main()
