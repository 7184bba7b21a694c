"""``python -m apex_pong.cli``: the ``apex-pong`` command."""

import sys

from apex_pong.cli import main

sys.exit(main())
