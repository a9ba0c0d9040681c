"""CurveZMQ keys of a fleet: made by ``flock deploy keys``, read by the administrator, the
host agents and the workers.

One certificate per party, in the fleet's key directory (``security.keys``):

- ``admin``: the administrator's server key (its public half goes to every host);
- ``robot-<id>``: each worker's client key (only the host running that robot gets the secret);
- ``host-<name>``: each host agent's client key (health reports).

The administrator knows every client by its public key; the ZAP user id it gives a key is
the key's name, which is also the routing id that client must use.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from administrator.auth import ServerKeys
from deploy.fleet.plan import Fleet
from shared.curve import CurveClientConfig, load_public, load_secret, public_path, secret_path, write_keypair

ADMIN = "admin"


def robot_key(robot: int) -> str:
    return f"robot-{robot}"


def host_key(host: str) -> str:
    return f"host-{host}"


def key_names(fleet: Fleet) -> list[str]:
    return [ADMIN, *(robot_key(r) for r in fleet.robot_ids), *(host_key(h.name) for h in fleet.hosts)]


def make_keys(fleet: Fleet, overwrite: bool = False, directory: str | Path | None = None) -> list[tuple[str, bool]]:
    """Create every missing certificate (all of them with ``overwrite``); ``(name, made)``."""
    d = Path(directory) if directory is not None else fleet.keys_dir
    return [(name, write_keypair(d, name, overwrite)[2]) for name in key_names(fleet)]


def server_keys(fleet: Fleet, directory: str | Path | None = None) -> ServerKeys:
    """The administrator's key pair and every client public key of the fleet."""
    d = Path(directory) if directory is not None else fleet.keys_dir
    public, secret = load_secret(secret_path(d, ADMIN))
    users = {}
    for name in key_names(fleet)[1:]:
        users[load_public(public_path(d, name))] = name
    return ServerKeys(public, secret, users)


def client_security(fleet: Fleet, name: str, directory: str | Path | None = None) -> CurveClientConfig:
    """The CURVE client configuration of key ``name`` (its secret, the admin's public key)."""
    if not fleet.curve:
        return CurveClientConfig()
    d = Path(directory) if directory is not None else fleet.keys_dir
    return CurveClientConfig(server_key=str(public_path(d, ADMIN)), key=str(secret_path(d, name)))


def host_files(fleet: Fleet, host: str, robots: list[int]) -> list[str]:
    """Key files a host needs: the admin's public key, its own secret, its robots' secrets
    (and the administrator's secret plus every public key when it runs the administrator)."""
    files = [f"{ADMIN}.key", f"{host_key(host)}.key_secret", *(f"{robot_key(r)}.key_secret" for r in robots)]
    if host == fleet.administrator.host:
        files += [f"{ADMIN}.key_secret", *(f"{n}.key" for n in key_names(fleet)[1:])]
    return sorted(set(files))


# -- one run's keys (flock run) -----------------------------------------------------------------


def make_run_keys(robots: list[int], parent: str | Path | None = None) -> Path:
    """Fresh CURVE keys for one ``flock run``: ``admin`` and ``robot-<id>`` for every robot,
    made with ``zmq.curve_keypair`` in a new directory only the owner may enter (0700, from
    :func:`tempfile.mkdtemp`; each secret file 0600 from its creation). The run's processes
    read them at start; the supervisor removes the directory when the run ends
    (:func:`remove_run_keys`). With them even a run on loopback takes orders only from the
    processes it started: another local process has no key the administrator knows."""
    d = Path(tempfile.mkdtemp(prefix="flock-run-keys-", dir=parent))
    try:
        for name in [ADMIN, *(robot_key(r) for r in robots)]:
            write_keypair(d, name)
    except BaseException:
        remove_run_keys(d)
        raise
    return d


def load_run_keys(directory: str | Path, robots: list[int]) -> ServerKeys:
    """The administrator's side of :func:`make_run_keys`: its key pair and the robots' public keys."""
    d = Path(directory)
    public, secret = load_secret(secret_path(d, ADMIN))
    return ServerKeys(public, secret, {load_public(public_path(d, robot_key(r))): robot_key(r) for r in robots})


def run_client_security(directory: str | Path, robot: int) -> CurveClientConfig:
    """A worker's side of :func:`make_run_keys`."""
    d = Path(directory)
    return CurveClientConfig(server_key=str(public_path(d, ADMIN)), key=str(secret_path(d, robot_key(robot))))


def remove_run_keys(directory: str | Path) -> None:
    """Delete a run's key directory (what :func:`make_run_keys` made, nothing else)."""
    d = Path(directory)
    if d.name.startswith("flock-run-keys-") and d.is_dir():
        shutil.rmtree(d, ignore_errors=True)
