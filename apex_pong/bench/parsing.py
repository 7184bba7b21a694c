"""The argument parser of every `apex-pong` command line: bad usage is one line and exit status 2.

No prefix abbreviations (``--env-step`` is not ``--env-steps``): a typo must not start a real run.
The benchmarks' own ``main(argv)`` parse with it (``python -m apex_pong.bench.<name>`` and
``apex-pong bench <name>`` alike), and so does the ``apex-pong`` command line, which sits above
the benchmarks: it lives here, below both, because nothing outside the command line imports it.
"""

from __future__ import annotations

import argparse
from typing import Any, NoReturn


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line and exit status 2, without abbreviations."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message.splitlines()[0] if message else 'bad usage'}\n")
