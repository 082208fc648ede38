"""What to fly with: ``swarm.toml`` (DESIGN.md §3) and connecting to every drone.

``swarm.toml`` follows Crazyswarm2's ``crazyflies.yaml``: settings in ``[all]``,
overridden per drone in ``[drones.NAME]``::

    [all]
    firmware_profile = "mellinger"
    log_rate_hz = 50
    [drones.cf1]
    uri = "radio://0/80/2M/E7E7E7E701"
    group = 1                    # bit index 0..7: group_mask = 1 << group
    initial_position = [0.0, 0.0, 0.0]

``group`` is a *bit index*, not a mask: the drone's ``hlCommander.groupmask``
is ``1 << group`` and a command with mask ``m`` reaches it when ``m == 0`` or
``m & (1 << group)``.  Default group 0 (mask 0x01).

`connect_all` opens cflib ``SyncCrazyflie`` links in parallel with one
deadline; log/param TOCs are cached in ``$XDG_CACHE_HOME/cf/toc`` (default
``~/.cache/cf/toc``) so a second connection skips the TOC download.
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from threading import Event
from typing import Any

from cflib.crazyflie import Crazyflie
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

N_GROUPS = 8
MIN_LOG_RATE_HZ = 100.0 / 255  # log period byte in 10 ms units: 1..255
MAX_LOG_RATE_HZ = 100.0
_SHARED_KEYS = {"group", "firmware_profile", "log_rate_hz"}
_DRONE_KEYS = _SHARED_KEYS | {"uri", "initial_position"}
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")
_SCHEMES = ("radio://", "udp://", "sim://", "usb://", "tcp://", "serial://")


class SwarmConfigError(ValueError):
    """swarm.toml is malformed; the message names the file and the drone."""


class ConnectError(RuntimeError):
    """Some drones did not connect; ``errors`` maps drone name -> reason."""

    def __init__(self, errors: Mapping[str, str]) -> None:
        self.errors = dict(errors)
        lines = "; ".join(
            reason if reason.startswith(f"{name}:") else f"{name}: {reason}"
            for name, reason in self.errors.items()
        )
        super().__init__(f"{len(self.errors)} drone(s) failed to connect: {lines}")


@dataclass(frozen=True)
class SwarmDrone:
    """One Crazyflie: ``group`` is the high-level commander group bit (0..7)."""

    name: str
    uri: str
    group: int = 0
    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, on the floor
    firmware_profile: str | None = None
    log_rate_hz: float = 50.0

    @property
    def group_mask(self) -> int:
        """``hlCommander.groupmask`` of this drone: ``1 << group``."""
        return 1 << self.group


@dataclass
class Swarm:
    """The drones to fly with; owns the in-process simulator when ``sim`` is set."""

    drones: tuple[SwarmDrone, ...]
    source: str = ""  # the swarm.toml path, or "sim"
    sim: Any = None  # groundstation.sim.inprocess.SimHandle
    _closed: bool = field(default=False, repr=False)

    def __iter__(self) -> Iterator[SwarmDrone]:
        return iter(self.drones)

    def __len__(self) -> int:
        return len(self.drones)

    @property
    def names(self) -> list[str]:
        return [d.name for d in self.drones]

    @property
    def uris(self) -> list[str]:
        return [d.uri for d in self.drones]

    def group_mask(self, names: Sequence[str] | None = None) -> int:
        """High-level commander mask reaching ``names`` (default: every drone): OR of 1 << group."""
        chosen = self.drones if names is None else [self[n] for n in names]
        mask = 0
        for drone in chosen:
            mask |= drone.group_mask
        return mask

    def __getitem__(self, name: str) -> SwarmDrone:
        for drone in self.drones:
            if drone.name == name:
                return drone
        raise KeyError(f"no drone {name!r} in the swarm ({', '.join(self.names)})")

    def close(self) -> None:
        """Stop the simulator this swarm started (idempotent)."""
        if self.sim is not None and not self._closed:
            self.sim.close()
        self._closed = True

    def __enter__(self) -> Swarm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------ swarm.toml


def _number(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SwarmConfigError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _settings(table: Mapping[str, Any], allowed: set[str], where: str) -> dict[str, Any]:
    """Validated settings of one table (``[all]`` or ``[drones.NAME]``)."""
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SwarmConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(allowed))})"
        )
    out: dict[str, Any] = {}
    if "uri" in table:
        uri = table["uri"]
        if not isinstance(uri, str) or not uri.startswith(_SCHEMES):
            raise SwarmConfigError(
                f"{where}: uri must be a string like radio://0/80/2M/E7E7E7E701, udp://host:port "
                f"or sim://N, got {uri!r}"
            )
        out["uri"] = uri
    if "group" in table:
        group = table["group"]
        if isinstance(group, bool) or not isinstance(group, int) or not 0 <= group < N_GROUPS:
            raise SwarmConfigError(
                f"{where}: group is a bit index 0..7 (mask 1 << group), got {group!r}"
            )
        out["group"] = group
    if "initial_position" in table:
        pos = table["initial_position"]
        if not isinstance(pos, list) or len(pos) != 3:
            raise SwarmConfigError(f"{where}: initial_position must be [x, y, z] in m, got {pos!r}")
        out["initial_position"] = tuple(_number(v, where, "initial_position") for v in pos)
    if "firmware_profile" in table:
        profile = table["firmware_profile"]
        if not isinstance(profile, str) or not profile:
            raise SwarmConfigError(f"{where}: firmware_profile must be a profile name")
        out["firmware_profile"] = profile
    if "log_rate_hz" in table:
        rate = _number(table["log_rate_hz"], where, "log_rate_hz")
        if not MIN_LOG_RATE_HZ <= rate <= MAX_LOG_RATE_HZ:
            raise SwarmConfigError(
                f"{where}: log_rate_hz must be within {MIN_LOG_RATE_HZ:.2f}..{MAX_LOG_RATE_HZ:g} "
                f"Hz (log periods are 10..2550 ms), got {rate:g}"
            )
        out["log_rate_hz"] = rate
    return out


def parse_swarm(document: Mapping[str, Any], source: str = "swarm.toml") -> Swarm:
    """`Swarm` from a parsed swarm.toml; errors name ``source`` and the drone."""
    unknown = sorted(set(document) - {"all", "drones"})
    if unknown:
        raise SwarmConfigError(f"{source}: unknown table(s) {', '.join(unknown)} (use [all], "
                               "[drones.NAME])")
    shared = document.get("all", {})
    drones_table = document.get("drones", {})
    if not isinstance(shared, dict) or not isinstance(drones_table, dict):
        raise SwarmConfigError(f"{source}: [all] and [drones.NAME] must be tables")
    defaults = _settings(shared, _SHARED_KEYS, f"{source} [all]")
    if not drones_table:
        raise SwarmConfigError(f"{source}: no drones (add a [drones.cf1] table with a uri)")
    drones, seen = [], {}
    for name, table in drones_table.items():
        where = f"{source} [drones.{name}]"
        if not _NAME.match(name):
            raise SwarmConfigError(f"{where}: drone names are letters, digits, _ and -")
        if not isinstance(table, dict):
            raise SwarmConfigError(f"{where}: must be a table")
        settings = {**defaults, **_settings(table, _DRONE_KEYS, where)}
        if "uri" not in settings:
            raise SwarmConfigError(f"{where}: uri is required")
        if settings["uri"] in seen:
            raise SwarmConfigError(
                f"{where}: uri {settings['uri']} is already used by drone {seen[settings['uri']]}"
            )
        seen[settings["uri"]] = name
        drones.append(SwarmDrone(name=name, **settings))
    return Swarm(tuple(drones), source=source)


def load_swarm(path: str | os.PathLike[str]) -> Swarm:
    """Read and validate a swarm.toml (raises `SwarmConfigError` naming file and drone)."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            document = tomllib.load(handle)
    except OSError as exc:
        raise SwarmConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SwarmConfigError(f"{path}: not valid TOML: {exc}") from exc
    return parse_swarm(document, source=str(path))


def sim_swarm(
    count: int,
    initial_positions: Sequence[Sequence[float]] | None = None,
    group: int = 0,
    **sim_options: Any,
) -> Swarm:
    """``count`` in-process simulated drones ``cf1..cfN`` at ``sim://0..N-1``.

    Starts `groundstation.sim.inprocess.start_inprocess` (options: loss,
    latency_ms, speed, seed, ...); closing the swarm stops the simulator.
    """
    if count < 1:
        raise SwarmConfigError(f"--sim needs at least one drone, got {count}")
    if initial_positions is not None and len(initial_positions) != count:
        raise SwarmConfigError(
            f"{count} simulated drones but {len(initial_positions)} initial positions"
        )
    from groundstation.sim.inprocess import start_inprocess

    handle = start_inprocess(count, initial_positions=initial_positions, **sim_options)
    try:
        truth = handle.swarm.truth_position
        drones = tuple(
            SwarmDrone(
                name=f"cf{i + 1}",
                uri=uri,
                group=group,
                initial_position=tuple(float(v) for v in truth[i]),
            )
            for i, uri in enumerate(handle.uris)
        )
    except BaseException:
        handle.close()
        raise
    return Swarm(drones, source="sim", sim=handle)


# ------------------------------------------------------------------ connections


def toc_cache_dir() -> Path:
    """Where cflib caches log/param TOCs: ``$XDG_CACHE_HOME/cf/toc`` or ``~/.cache/cf/toc``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cf" / "toc"


def init_cflib() -> None:
    """Initialise cflib's link drivers once (radio, usb, udp, ...)."""
    import cflib.crtp

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()
    try:  # the sim:// driver, when the simulator package is present
        from groundstation.sim import link
    except ImportError:
        return
    link.register()


class TimedSyncCrazyflie(SyncCrazyflie):
    """`SyncCrazyflie` whose waits have deadlines (cflib's own wait forever).

    Built on cflib 0.1.x's SyncCrazyflie callbacks; ``name`` labels errors.
    """

    def __init__(self, link_uri: str, cf: Crazyflie | None = None, name: str = "") -> None:
        super().__init__(link_uri, cf=cf)
        self.name = name or link_uri

    def open_link(self, timeout: float | None = 10.0) -> None:  # type: ignore[override]
        """Connect and fetch the TOCs within ``timeout`` s, else `TimeoutError`."""
        if self.is_link_open():
            raise RuntimeError(f"{self.name}: link already open")
        self._add_callbacks()
        self._connect_event = event = Event()
        self._params_updated_event.clear()
        self.cf.open_link(self._link_uri)
        finished = event.wait(timeout)
        self._connect_event = None
        if finished and self._is_link_open:
            return
        self._remove_callbacks()
        self._params_updated_event.clear()
        self.cf.close_link()
        if not finished:
            raise TimeoutError(f"{self.name}: no connection to {self._link_uri} within {timeout} s")
        # cflib appends tracebacks after a blank line and details on further lines
        text = str(self._error_message or "no reason given").split("\n\n")[0]
        reason = " ".join(line.strip() for line in text.splitlines() if line.strip())
        raise ConnectionError(f"{self.name}: connecting to {self._link_uri} failed: {reason}")

    def wait_for_params(self, timeout: float | None = 10.0) -> None:  # type: ignore[override]
        """Wait for the parameter values, at most ``timeout`` s (`TimeoutError`)."""
        if not self._params_updated_event.wait(timeout):
            raise TimeoutError(f"{self.name}: parameter values not received within {timeout} s")

    def close_link(self, timeout: float = 5.0) -> None:  # type: ignore[override]
        # cancel cflib's pending resend timers first: they would fire on a closed link
        patterns = getattr(self.cf, "_answer_patterns", {})
        for pattern in list(patterns):
            timer = patterns.pop(pattern, None)
            if timer is not None:
                timer.cancel()
        if self.is_link_open():
            self._disconnect_event = event = Event()
            self.cf.close_link()
            event.wait(timeout)
            self._disconnect_event = None
            self._params_updated_event.clear()


class Connections(Mapping[str, SyncCrazyflie]):
    """Open links by drone name; a context manager that closes them all."""

    def __init__(self, links: Mapping[str, TimedSyncCrazyflie], drones: Sequence[SwarmDrone],
                 seconds: Mapping[str, float]) -> None:
        self._links = dict(links)
        self.drones = {d.name: d for d in drones}
        self.connect_seconds = dict(seconds)  # wall s each drone took to connect

    def __getitem__(self, name: str) -> SyncCrazyflie:
        return self._links[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._links)

    def __len__(self) -> int:
        return len(self._links)

    def close(self) -> None:
        _close_all(self._links.values())
        self._links.clear()

    def __enter__(self) -> Connections:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _close_all(links) -> None:
    threads = [threading.Thread(target=link.close_link, daemon=True) for link in links]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(6.0)


def connect_all(
    drones: Sequence[SwarmDrone] | Swarm,
    timeout: float = 10.0,
    cache_dir: str | os.PathLike[str] | None = None,
    wait_params: bool = True,
) -> Connections:
    """Connect every drone in parallel within ``timeout`` s (one deadline for all).

    ``cache_dir``: TOC cache (default `toc_cache_dir`; ``""`` disables it).
    ``wait_params``: also wait for parameter values (cflib's fully connected).
    On any failure every opened link is closed and `ConnectError` names each
    failed drone and why.
    """
    drones = list(drones)
    names = [d.name for d in drones]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate drone names in {names}")
    init_cflib()
    cache = str(toc_cache_dir() if cache_dir is None else cache_dir) or None
    if cache:  # cflib's TocCache races on makedirs when drones connect in parallel
        os.makedirs(cache, exist_ok=True)
    deadline = time.monotonic() + timeout
    links: dict[str, TimedSyncCrazyflie] = {}
    errors: dict[str, str] = {}
    seconds: dict[str, float] = {}
    lock = threading.Lock()

    def connect(drone: SwarmDrone) -> None:
        began = time.monotonic()
        scf = TimedSyncCrazyflie(drone.uri, cf=Crazyflie(rw_cache=cache), name=drone.name)
        try:
            scf.open_link(timeout=max(0.0, deadline - time.monotonic()))
            with lock:
                links[drone.name] = scf  # so it is closed on any later failure
            if wait_params:
                scf.wait_for_params(timeout=max(0.0, deadline - time.monotonic()))
        except Exception as exc:  # noqa: BLE001 - reported per drone
            with lock:
                errors[drone.name] = str(exc) or type(exc).__name__
            return
        seconds[drone.name] = time.monotonic() - began

    threads = [threading.Thread(target=connect, args=(d,), name=f"connect-{d.name}", daemon=True)
               for d in drones]
    for thread in threads:
        thread.start()
    for thread, drone in zip(threads, drones, strict=True):
        thread.join(max(0.0, deadline - time.monotonic()) + 1.0)
        if thread.is_alive():
            with lock:
                errors.setdefault(drone.name, f"{drone.name}: still connecting to {drone.uri} "
                                              f"after {timeout} s")
    if errors:
        with lock:
            opened = list(links.values())
        _close_all(opened)
        raise ConnectError({n: errors[n] for n in names if n in errors})
    return Connections({n: links[n] for n in names}, drones, seconds)
