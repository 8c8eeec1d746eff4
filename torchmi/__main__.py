"""``python -m torchmi ...``: the ``torchmi`` console script (:func:`torchmi.cli.main`)."""

from torchmi.cli import main

raise SystemExit(main())
