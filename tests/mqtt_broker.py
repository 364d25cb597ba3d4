"""A real MQTT broker process for the tests, on a free port of 127.0.0.1.

mosquitto when it is installed (Debian's `mosquitto`; CI installs it), otherwise amqtt, the pure-Python
broker from PyPI (in the `test` extra), so the suite passes on a fresh machine too. Set
TUBEFLIGHT_TEST_BROKER=mosquitto|amqtt to force one.

    broker = Broker.start()            # or: with Broker.start() as broker: ...
    broker.host, broker.port, broker.url   # "mqtt://127.0.0.1:PORT"
    broker.kill()                       # SIGKILL: the broker dies as a crashed one would
    broker.suspend(); broker.resume()   # SIGSTOP/SIGCONT: a hung broker (connections open, no answers)
    broker.restart()                    # same port, fresh process (no persistence)
    broker.stop()

Only loopback: every listener binds 127.0.0.1.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from conftest import free_port


def mosquitto_path() -> str | None:
    return shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None
    )


def amqtt_available() -> bool:
    try:
        import amqtt  # type: ignore[import-untyped]  # noqa: F401  # no type information
    except ImportError:
        return False
    return True


def available_kinds() -> list[str]:
    kinds = []
    if mosquitto_path():
        kinds.append("mosquitto")
    if amqtt_available():
        kinds.append("amqtt")
    return kinds


def default_kind() -> str | None:
    forced = os.environ.get("TUBEFLIGHT_TEST_BROKER")
    if forced:
        return forced
    kinds = available_kinds()
    return kinds[0] if kinds else None


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        try:
            s.connect(("127.0.0.1", port))
        except OSError:
            return False
        return True


@dataclass
class Broker:
    kind: str
    port: int
    workdir: Path
    tls: dict | None = None  # {"cafile", "certfile", "keyfile"} for a TLS listener (mosquitto only)
    passwords: dict | None = None  # {user: password}; anonymous refused when set (mosquitto only)
    proc: subprocess.Popen | None = field(default=None, repr=False)
    host: str = "127.0.0.1"

    @classmethod
    def start(cls, kind: str | None = None, port: int | None = None, *, tls: dict | None = None,
              passwords: dict | None = None) -> Broker:
        kind = kind or default_kind()
        if kind is None:
            raise RuntimeError("no MQTT broker: install mosquitto (apt-get install mosquitto) or amqtt (pip)")
        if (tls or passwords) and kind != "mosquitto":
            raise RuntimeError("TLS and password tests need mosquitto")
        workdir = Path(tempfile.mkdtemp(prefix=f"tubeflight-{kind}-"))
        os.chmod(workdir, 0o755)
        b = cls(kind=kind, port=port or free_port(socket.SOCK_STREAM), workdir=workdir, tls=tls,
                passwords=passwords)
        b._spawn()
        return b

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://127.0.0.1:{self.port}"

    def _config(self) -> list[str]:
        if self.kind == "mosquitto":
            lines = [f"listener {self.port} 127.0.0.1", "persistence false", "log_dest stderr",
                     "log_type error", "log_type warning"]
            if os.geteuid() == 0:
                lines.append("user root")  # stay root: it must read our temporary files
            if self.passwords:
                pw = self.workdir / "passwd"
                pw.write_text("")
                for user, password in self.passwords.items():
                    subprocess.run(["mosquitto_passwd", "-b", str(pw), user, password], check=True,
                                   capture_output=True)
                lines += ["allow_anonymous false", f"password_file {pw}"]
            else:
                lines.append("allow_anonymous true")
            if self.tls:
                lines += [f"cafile {self.tls['cafile']}", f"certfile {self.tls['certfile']}",
                          f"keyfile {self.tls['keyfile']}"]
            path = self.workdir / "mosquitto.conf"
            path.write_text("\n".join(lines) + "\n")
            exe = mosquitto_path()
            assert exe is not None  # kind "mosquitto" is chosen only when it is installed
            return [exe, "-c", str(path)]
        if self.kind == "amqtt":
            path = self.workdir / "amqtt.yaml"
            path.write_text(
                "listeners:\n  default:\n    type: tcp\n"
                f"    bind: 127.0.0.1:{self.port}\n"
                "plugins:\n  amqtt.plugins.authentication.AnonymousAuthPlugin:\n    allow_anonymous: true\n"
            )
            code = "import sys; from amqtt.scripts.broker_script import main; sys.argv[0] = 'amqtt'; main()"
            return [sys.executable, "-c", code, "-c", str(path)]
        raise RuntimeError(f"unknown broker kind {self.kind!r} (mosquitto or amqtt)")

    def _spawn(self, timeout_s: float = 15.0) -> None:
        log = open(self.workdir / "broker.log", "ab")
        self.proc = subprocess.Popen(self._config(), stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.kind} exited with {self.proc.returncode}: {self.log_tail()}")
            if _port_open(self.port):
                return
            time.sleep(0.05)
        self.kill()
        raise RuntimeError(f"{self.kind} did not listen on 127.0.0.1:{self.port}: {self.log_tail()}")

    def log_tail(self, n: int = 2000) -> str:
        try:
            return (self.workdir / "broker.log").read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def kill(self) -> None:
        """Kill the broker with SIGKILL (no clean shutdown), and wait for it."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def suspend(self) -> None:
        """SIGSTOP: the broker hangs (its TCP connections stay open but nothing is answered)."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)

    def restart(self) -> None:
        self.kill()
        self._spawn()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.resume()
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.kill()
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> Broker:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def make_test_tls(directory: Path) -> dict:
    """A throwaway CA and a server certificate for 127.0.0.1/localhost (cryptography), as PEM files."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "tubeflight test CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    directory.mkdir(parents=True, exist_ok=True)
    paths = {"cafile": directory / "ca.pem", "certfile": directory / "server.pem",
             "keyfile": directory / "server.key"}
    paths["cafile"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["certfile"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths["keyfile"].write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                   serialization.PrivateFormat.TraditionalOpenSSL,
                                                   serialization.NoEncryption()))
    return {k: str(v) for k, v in paths.items()}
