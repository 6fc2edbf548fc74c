"""``trackerd keygen DIR [--name NAME]``: create a ZeroMQ CURVE key pair (``NAME.key`` public,
``NAME.key_secret`` secret, mode 0600) with ``zmq.auth.create_certificates``.

Make one pair for the daemon (``--name server``; its secret file goes into the daemon's config as
``publisher.curve.server_secret_key``) and one per subscriber; copy each subscriber's public ``.key``
into the daemon's ``publisher.curve.authorized_keys`` directory and give the subscriber the server's
public key. The command prints both steps with this pair's paths, the daemon's part as the YAML to
put in its configuration.
"""
from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path

from trackerd.errors import InputError

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, help="directory for the key files (created, mode 0700)")
    p.add_argument("--name", default="server", help="base name of the files (default: server)")
    p.add_argument("--force", action="store_true", help="overwrite an existing key pair of that name")


def keygen(directory: Path, name: str = "server", force: bool = False) -> tuple[Path, Path]:
    """Create the pair; returns (public file, secret file)."""
    import zmq
    import zmq.auth

    if not _NAME.match(name):
        raise InputError(None, "--name", "letters, digits, '_', '.', '-' (not starting with '.' or '-')", name)
    if not zmq.has("curve"):
        raise InputError(None, "libzmq", "a libzmq built with CURVE support", zmq.zmq_version())
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise InputError(directory, "dir", "a directory", "a file")
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    pub, sec = directory / f"{name}.key", directory / f"{name}.key_secret"
    if not force:
        for f in (pub, sec):
            if f.exists():
                raise InputError(f, "file", "no existing key of that name (use --force to replace it)", "exists")
    old = os.umask(0o077)           # the secret file never exists world-readable, not even briefly
    try:
        p, s = zmq.auth.create_certificates(directory, name)
    finally:
        os.umask(old)
    os.chmod(s, 0o600)
    os.chmod(p, 0o644)
    return Path(p), Path(s)


def hint(pub: Path, sec: Path) -> str:
    """What to do with the pair: the daemon's configuration (YAML, valid as it stands) and the
    subscriber's command line."""
    pub, sec = Path(pub).absolute(), Path(sec).absolute()
    clients = pub.parent / "authorized_keys"
    return (f"if this pair is the daemon's, put this in its configuration (copy each subscriber's public .key "
            f"into {clients}):\n"
            f"publisher:\n"
            f"  curve:\n"
            f"    server_secret_key: {json.dumps(str(sec))}\n"
            f"    authorized_keys: {json.dumps(str(clients))}\n"
            f"if it is a subscriber's, copy {pub.name} into the daemon's authorized_keys folder and run:\n"
            f"  trackerd listen ENDPOINT --curve-server-key SERVER.key --curve-client-key {sec}")


def run(args) -> int:
    pub, sec = keygen(args.dir, args.name, args.force)
    print(f"public key: {pub}")
    print(f"secret key: {sec}  (keep private)")
    print(hint(pub, sec))
    return 0
