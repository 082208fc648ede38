"""The ``cf`` command line (DESIGN.md §2).

Each sub-command lives in its own module under ``groundstation.cli`` and
exposes a click command or group named ``command``; this module only
assembles them, so commands can be written and tested independently.
"""

from __future__ import annotations

import importlib

import click

# module name under groundstation.cli -> exposes `command`
_SUBCOMMANDS = ("plan", "upload", "fly", "mission", "sim", "log", "params", "mavlink", "swarm")


class _LazyGroup(click.Group):
    """Imports a sub-command's module only when it is used (fast ``cf --help``)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name in _SUBCOMMANDS if self._load(name) is not None]

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        return self._load(name) if name in _SUBCOMMANDS else None

    @staticmethod
    def _load(name: str) -> click.Command | None:
        try:
            module = importlib.import_module(f"groundstation.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"groundstation.cli.{name}":
                return None  # not built yet
            raise
        return module.command


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cf-groundstation")
def main() -> None:
    """cf: plan, pack, upload, fly and analyse Crazyflie swarm missions.

    Every command works against simulated Crazyflies (--sim N) as well as real
    ones (--swarm SWARM.toml).  Exit codes: 0 ok, 1 operational failure,
    2 usage or input error, 3 safety refusal.
    """
