"""``python -m comparisons.tooling.bench``: the same command as ``diffsub bench``."""

import sys

from comparisons.tooling.cli import cli

cli(["bench", *sys.argv[1:]], prog_name="python -m comparisons.tooling.bench")
