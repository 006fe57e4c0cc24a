"""``python -m omnisat_train.cli``: the same as the ``omnisat-train`` console script."""

from omnisat_train.cli import main

raise SystemExit(main())
