"""CurveZMQ keys: certificate files, and which endpoints may go without them.

Every key is a pair of Z85 strings (40 characters each) in a ZeroMQ certificate file, the
format ``zmq.auth.load_certificate`` reads: ``NAME.key`` holds the public key only,
``NAME.key_secret`` both. Secret files are created readable by their owner only (mode 0600,
set when the file is created, not after) and are refused when anyone else can read them.

Names (one certificate each, made by ``flock deploy keys``): ``admin`` (the administrator's
server key), ``robot-<id>`` (a worker; also its ZAP user id and routing id), ``host-<name>``
(a host agent reporting health).

The rule for plain (unencrypted) ZeroMQ: only where the caller asked for it and every
endpoint is on this machine's loopback (or ipc/inproc). :func:`require_loopback` enforces it.
"""

from __future__ import annotations

import ipaddress
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

import zmq

from shared.errors import ConfigError

KEY_LEN = 40
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,80}")
_LINE = re.compile(r'^\s*(public|secret)-key\s*=\s*"([^"]{40})"\s*$')


def _check_name(name: str) -> str:
    if not _NAME.fullmatch(name):
        raise ConfigError(f"key name {name!r}: letters, digits and _.- only")
    return name


def public_path(directory: str | Path, name: str) -> Path:
    return Path(directory) / f"{_check_name(name)}.key"


def secret_path(directory: str | Path, name: str) -> Path:
    return Path(directory) / f"{_check_name(name)}.key_secret"


def _cert_text(public: str, secret: str | None) -> str:
    lines = [
        "#   visflock CurveZMQ certificate (ZeroMQ's certificate format)",
        "#   " + ("SECRET: keep it on the host that uses it, mode 0600" if secret else "public key"),
        "metadata",
        "curve",
        f'    public-key = "{public}"',
    ]
    if secret is not None:
        lines.append(f'    secret-key = "{secret}"')
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str, mode: int) -> None:
    # O_EXCL + the mode at creation: no moment where the secret is readable by others.
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.write(fd, text.encode())
        os.fchmod(fd, mode)  # the umask may have removed bits we want (never adds any)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def write_keypair(directory: str | Path, name: str, overwrite: bool = False) -> tuple[Path, Path, bool]:
    """Create ``NAME.key`` and ``NAME.key_secret`` in ``directory`` (made 0700 if new).
    Existing keys are kept unless ``overwrite``. Returns the paths and whether keys were made."""
    d = Path(directory)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    pub, sec = public_path(d, name), secret_path(d, name)
    if pub.exists() and sec.exists() and not overwrite:
        load_secret(sec)  # refuse to keep a broken or world-readable secret silently
        return pub, sec, False
    public, secret = (k.decode() for k in zmq.curve_keypair())
    _write(sec, _cert_text(public, secret), 0o600)
    _write(pub, _cert_text(public, None), 0o644)
    return pub, sec, True


def _parse(path: Path) -> dict[str, str]:
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise ConfigError(f"key file {path}: not found (run flock deploy keys)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"key file {path}: unreadable ({exc})") from None
    keys = {}
    for line in text.splitlines():
        m = _LINE.match(line)
        if m:
            keys[m.group(1)] = m.group(2)
    if "public" not in keys:
        raise ConfigError(f"key file {path}: no public-key line")
    return keys


def load_public(path: str | Path) -> bytes:
    """The Z85 public key in a certificate file (public or secret)."""
    return _parse(Path(path))["public"].encode()


def load_secret(path: str | Path) -> tuple[bytes, bytes]:
    """``(public, secret)`` from a secret certificate, refused if group or others may read it."""
    p = Path(path)
    keys = _parse(p)
    if "secret" not in keys:
        raise ConfigError(f"key file {p}: no secret-key line (is it the .key_secret file?)")
    mode = stat.S_IMODE(p.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(f"key file {p}: mode {mode:04o} lets others read a secret key (chmod 600 it)")
    return keys["public"].encode(), keys["secret"].encode()


@dataclass(frozen=True)
class CurveClientConfig:
    """A CURVE client's keys: ``server_key`` the server's public certificate, ``key`` this
    client's secret certificate. Both empty: plain ZeroMQ, allowed on loopback only."""

    server_key: str = ""
    key: str = ""

    def __post_init__(self) -> None:
        if bool(self.server_key) != bool(self.key):
            raise ConfigError(
                f"security: server_key = {self.server_key!r} and key = {self.key!r}: "
                "give both (CURVE) or neither (plain, loopback only)"
            )

    @property
    def enabled(self) -> bool:
        return bool(self.key)


def is_loopback(endpoint: str) -> bool:
    """Whether a ZeroMQ endpoint stays on this machine: ipc/inproc, or tcp on a loopback
    address (127.0.0.0/8, ::1, localhost)."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    rest = endpoint[len("tcp://") :]
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    host = host.split(";")[-1].strip("[]")  # "source;dest" form: the destination decides
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # "*", interface names and host names may reach other machines


def require_loopback(endpoints: list[str], what: str) -> None:
    """Plain ZeroMQ only on loopback: raise ConfigError naming the first endpoint that is not."""
    for e in endpoints:
        if not is_loopback(e):
            raise ConfigError(
                f"{what}: endpoint {e!r} is not loopback; plain ZeroMQ is allowed only on "
                "loopback: configure CURVE keys (flock deploy keys)"
            )
