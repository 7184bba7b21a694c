"""Moved to :mod:`apex_pong.run.init_from` (this alias goes once nothing imports it from here)."""

import sys

from apex_pong.run import init_from as _moved

sys.modules[__name__] = _moved
