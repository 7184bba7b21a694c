"""Moved to :mod:`apex_pong.run.records` (this alias goes once nothing imports it from here)."""

import sys

from apex_pong.run import records as _moved

sys.modules[__name__] = _moved
