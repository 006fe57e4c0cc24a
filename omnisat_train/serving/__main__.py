"""``python -m omnisat_train.serving CHECKPOINT [--port N]``: the policy server (see :mod:`.entry`)."""

import sys

from omnisat_train.serving.entry import serve_main

sys.exit(serve_main(prog="python -m omnisat_train.serving"))
