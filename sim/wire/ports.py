"""Who holds a busy local port (psutil), for the simulator's bind errors.

`port_in_use_message("udp", host, port)` -> "udp 127.0.0.1:14580 is already in use by pid 1234 (python -m sim
...)", from psutil.net_connections (without the owner when it cannot be found: another network namespace or
user). The simulator keeps its own copy: sim and offboard never import each other.
"""

from __future__ import annotations

import errno
import os
import socket

import psutil


def port_in_use_message(proto: str, host: str, port: int) -> str:
    """'udp 127.0.0.1:14540 is already in use by pid N (...)' (without the owner when it cannot be found)."""
    try:
        held = [c for c in psutil.net_connections(proto) if c.pid and c.laddr and c.laddr.port == port]
    except (psutil.Error, OSError):
        held = []
    wild = ("0.0.0.0", "::", "")
    pids = {c.pid: None for c in held if (proto == "udp" or c.status == psutil.CONN_LISTEN)  # TCP: LISTEN holds
            and (c.laddr.ip.removeprefix("::ffff:") in (host, *wild) or host in wild)}
    by = " (by a process not visible here)"
    if pids:
        by = " by " + ", ".join(f"pid {pid} ({_command(pid)})" for pid in list(pids)[:3])
    return f"{proto} {host}:{port} is already in use{by}"


def _command(pid: int) -> str:
    """The process's command line on one line, at most 80 characters ("python -m sim ...")."""
    try:
        args = psutil.Process(pid).cmdline()
    except psutil.Error:
        return "?"
    if args and os.path.basename(args[0]).startswith("python"):
        args[0] = os.path.basename(args[0])
    text = " ".join(" ".join(args).split())
    return text if len(text) <= 80 else text[:77] + "..."


def bind_or_say(sock: socket.socket, proto: str, listen: tuple[str, int]) -> None:
    """Bind ``sock`` to ``listen``; if the address is taken, close it and raise an OSError whose text names the
    address and the process holding it (any other bind error is raised as it is, after closing)."""
    try:
        sock.bind(listen)
    except OSError as exc:
        sock.close()
        if exc.errno != errno.EADDRINUSE:
            raise
        raise OSError(exc.errno, port_in_use_message(proto, listen[0], listen[1])) from None
