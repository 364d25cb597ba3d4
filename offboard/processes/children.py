"""Child processes and ports: a child that dies with its parent, and who holds a busy port (psutil).

`exit_with_parent(pid)` is a Popen ``preexec_fn``: the child gets SIGTERM when its parent dies, even by SIGKILL
(Linux PR_SET_PDEATHSIG); elsewhere a no-op. `port_owner("udp", host, port)` names the process that holds a local
port ("pid 1234 (python -m sim ...)"), from psutil.net_connections, or "" when it cannot be found (another
network namespace or user).
"""

from __future__ import annotations

import os
import signal
import sys

import psutil

PR_SET_PDEATHSIG = 1


def exit_with_parent(parent_pid: int, sig: int = signal.SIGTERM):
    """A preexec_fn: the child gets ``sig`` when the process ``parent_pid`` dies (Linux); elsewhere a no-op."""

    def preexec() -> None:
        if not sys.platform.startswith("linux"):
            return
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        except (OSError, AttributeError):
            return
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(0)

    return preexec


def port_owner(proto: str, host: str, port: int) -> str:
    """'pid N (command line)' of the process(es) (up to 3) holding the local ``proto`` ("udp"/"tcp") port, or ""."""
    wild = ("0.0.0.0", "::", "")
    try:
        conns = psutil.net_connections(proto)  # IPv4 and IPv6; pid None for a socket not ours to see
    except (psutil.Error, OSError):
        return ""
    pids = dict.fromkeys(c.pid for c in conns if c.pid and c.laddr and c.laddr.port == port
                         and (proto == "udp" or c.status == psutil.CONN_LISTEN)  # a TCP port is held by LISTEN
                         and (c.laddr.ip.removeprefix("::ffff:") in (host, *wild) or host in wild))
    return ", ".join(f"pid {pid} ({_cmdline(pid)})" for pid in list(pids)[:3])


def _cmdline(pid: int) -> str:
    try:
        args = psutil.Process(pid).cmdline()
    except psutil.Error:
        return "?"
    if args and os.path.basename(args[0]).startswith("python"):
        args[0] = os.path.basename(args[0])
    text = " ".join(" ".join(args).split())  # one line, whatever the arguments hold
    return text if len(text) <= 80 else text[:77] + "..."


def port_in_use_message(proto: str, host: str, port: int) -> str:
    """'udp 127.0.0.1:14540 is already in use by pid N (...)' (without the owner when it cannot be found)."""
    owner = port_owner(proto, host, port)
    by = f" by {owner}" if owner else " (by a process not visible here)"
    return f"{proto} {host}:{port} is already in use{by}"
