"""The one rich console the commands write to: stderr, wide even when piped (DESIGN.md §2)."""

from __future__ import annotations

import sys

from rich.console import Console

# rich assumes 80 columns when stderr is a pipe or a CI log; tables of a swarm need more
stderr = Console(stderr=True, width=None if sys.stderr.isatty() else 120)
