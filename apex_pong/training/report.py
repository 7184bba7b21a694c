"""Moved to :mod:`apex_pong.run.report` (this alias goes once nothing imports it from here)."""

import sys

from apex_pong.run import report as _moved

sys.modules[__name__] = _moved
