"""``python -m mvs_cli.cli``: the ``mvs`` command."""

from mvs_cli.cli.app import main

main()
