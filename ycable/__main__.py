"""``python -m ycable``: the same command line as the installed ``ycable`` script."""

from ycable.cli import main

raise SystemExit(main())
