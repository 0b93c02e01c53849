"""``python -m giftcli`` runs the ``gift`` command."""

from giftcli.cli import main

main()
