"""A private network of Linux network namespaces for the multi-host test.

Each "host" is a namespace with one veth interface and its own address on 10.77.0.0/24;
the other ends of the veth pairs sit on a bridge inside a switch namespace of its own,
so nothing is added to the machine's own network namespace and no traffic can leave
the hosts the test made. Every name starts with PREFIX, so leftovers of a crashed run
are found and removed before a new one starts.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import subprocess
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

PREFIX = "sgt-"
SWITCH = f"{PREFIX}switch"
SUBNET = "10.77.0"
CLONE_NEWNET = 0x40000000
T = TypeVar("T")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def unavailable_reason() -> str | None:
    """Why namespaces cannot be made here, or None when they can."""
    if os.geteuid() != 0:
        return "not root"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"{PREFIX}probe"
    try:
        _ip("netns", "add", probe)
    except subprocess.CalledProcessError as exc:
        return f"`ip netns add` failed: {exc.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "delete", probe], capture_output=True)
    return None


def existing() -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], check=True, capture_output=True, text=True)
    return [line.split()[0] for line in out.stdout.splitlines() if line.strip()]


def remove_all() -> None:
    """Delete every namespace this module makes (their veths and bridge go with them),
    first killing what still runs inside them (a crashed run's servers)."""
    for name in existing():
        if not name.startswith(PREFIX):
            continue
        pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True)
        for pid in pids.stdout.split():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
        subprocess.run(["ip", "netns", "delete", name], capture_output=True)


@dataclass(frozen=True)
class Host:
    name: str  # short, e.g. "a"
    address: str

    @property
    def netns(self) -> str:
        return f"{PREFIX}{self.name}"

    def argv(self, command: list[str]) -> list[str]:
        """``command`` run inside this host's namespace."""
        return ["ip", "netns", "exec", self.netns, *command]


def make_network(names: list[str]) -> dict[str, Host]:
    """Hosts ``names`` on one bridge, addresses 10.77.0.1, .2, ... in that order."""
    _ip("netns", "add", SWITCH)
    _ip("-n", SWITCH, "link", "set", "lo", "up")
    _ip("-n", SWITCH, "link", "add", "br0", "type", "bridge")
    _ip("-n", SWITCH, "link", "set", "br0", "up")
    hosts: dict[str, Host] = {}
    for index, name in enumerate(names, start=1):
        host = Host(name=name, address=f"{SUBNET}.{index}")
        _ip("netns", "add", host.netns)
        _ip("-n", host.netns, "link", "set", "lo", "up")
        port = f"port-{name}"
        _ip(
            "-n",
            SWITCH,
            "link",
            "add",
            port,
            "type",
            "veth",
            "peer",
            "name",
            "eth0",
            "netns",
            host.netns,
        )
        _ip("-n", SWITCH, "link", "set", port, "master", "br0")
        _ip("-n", SWITCH, "link", "set", port, "up")
        _ip("-n", host.netns, "addr", "add", f"{host.address}/24", "dev", "eth0")
        _ip("-n", host.netns, "link", "set", "eth0", "up")
        hosts[name] = host
    return hosts


def _enter(netns: str) -> None:
    """Move the calling thread (only) into ``netns``: sockets it opens live there."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{netns}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            errno = ctypes.get_errno()
            raise OSError(errno, f"setns into {netns}: {os.strerror(errno)}")
    finally:
        os.close(fd)


class InHost:
    """Runs callables on one thread that lives in a host's namespace, so the test can
    speak to the hosts' servers as a client on that host would."""

    def __init__(self, host: Host) -> None:
        self.host = host
        self._pool = ThreadPoolExecutor(
            1, f"in-{host.netns}", initializer=_enter, initargs=(host.netns,)
        )

    def __call__(self, function: Callable[[], T]) -> T:
        return self._pool.submit(function).result()

    def close(self) -> None:
        self._pool.shutdown(wait=True)


@contextlib.contextmanager
def network(names: list[str]) -> Iterator[dict[str, Host]]:
    """The hosts, removed at the end whatever happens (and any leftovers first)."""
    remove_all()
    try:
        yield make_network(names)
    finally:
        remove_all()
