"""``sarbot certs``: a test CA, the server's certificate, logins and secured zenoh configs.

One run makes everything a fleet needs for the secured robot ↔ server link (DESIGN §6)::

    OUT/ca/          ca.pem, ca.key              keep offline; signs the server certificate
    OUT/server/      server.pem, server.key      the server router's TLS identity
                     usrpwd.txt                  every login (robots and "center")
                     server-router.json5         TLS + user/password + access control
                     center-service.json5        for the center's own services
    OUT/robots/rN/   ca.pem                      to check the server's certificate
                     robot-router.json5          TLS to the server, logs in as rN
                     local-usrpwd.txt            the robot's own services' login
                     robot-service.json5         for the robot's services

Copy ``server/`` to the server and ``robots/rN/`` to robot rN. The configs are rendered
from the templates in ``deploy/zenoh/secure/``. Running it again keeps the CA, the server
certificate (unless its host names change or it expires within 30 days) and every
existing password; a robot left out of ``--robots`` loses its login and its permissions.
Certificates come from the ``openssl`` command (present on Debian-based systems).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
import shutil
import string
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import keys

TEMPLATES = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "secure"
#: The server router's name inside docker-compose, always in the certificate.
COMPOSE_HOST = "server-router"
CENTER_USER = "center"
LOCAL_USER = "services"
ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
]
RENEW_BEFORE_S = 30 * 86400


class CertsError(RuntimeError):
    """Something needed to make the bundle is missing or failed; the message says what."""


@dataclass(frozen=True)
class Ports:
    tls: int = 7447  # the server's TLS port, for the robots
    internal: int = 7448  # the server's plain TCP port, for the center's services
    robot: int = 7447  # each robot router's port, for the robot's services


def _openssl(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertsError("the `openssl` command is needed (apt-get install openssl)")
    proc = subprocess.run([exe, *args], capture_output=True, text=True, check=False)
    if check and proc.returncode != 0:
        raise CertsError(f"openssl {args[0]} failed: {proc.stderr.strip()}")
    return proc


def _write(path: Path, text: str, secret: bool) -> None:
    """Write atomically; secrets are readable by their owner only (0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, 0o600 if secret else 0o644)
    os.replace(tmp, path)


def _openssl_config(directory: Path, extensions: dict[str, str]) -> Path:
    """A minimal openssl config, so the system's defaults never add or clash with ours."""
    lines = ["[req]", "distinguished_name = dn", "prompt = no", "[dn]", "CN = unused", "[ext]"]
    lines += [f"{k} = {v}" for k, v in extensions.items()]
    path = directory / "openssl.cnf"
    path.write_text("\n".join(lines) + "\n")
    return path


def make_ca(directory: Path, days: int) -> None:
    """A self-signed EC P-256 CA: ``ca.pem`` and ``ca.key``."""
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cnf = _openssl_config(Path(tmp), {
            "basicConstraints": "critical,CA:TRUE,pathlen:0",
            "keyUsage": "critical,keyCertSign,cRLSign",
            "subjectKeyIdentifier": "hash",
        })
        key = Path(tmp) / "ca.key"
        _openssl("req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                 "-nodes", "-keyout", str(key), "-out", str(Path(tmp) / "ca.pem"), "-days", str(days),
                 "-subj", "/CN=sarbot fleet CA", "-config", str(cnf), "-extensions", "ext")
        _write(directory / "ca.key", key.read_text(), secret=True)
        _write(directory / "ca.pem", (Path(tmp) / "ca.pem").read_text(), secret=False)


def subject_alt_names(hosts: list[str]) -> list[str]:
    """``DNS:name`` or ``IP:addr`` for localhost, 127.0.0.1, the compose name and ``hosts``."""
    out: list[str] = []
    for host in ["localhost", "127.0.0.1", COMPOSE_HOST, *hosts]:
        try:
            entry = f"IP:{ipaddress.ip_address(host)}"
        except ValueError:
            entry = f"DNS:{host}"
        if entry not in out:
            out.append(entry)
    return out


def endpoint_host(host: str) -> str:
    """``[addr]`` for an IPv6 address, as a zenoh endpoint writes it; names unchanged."""
    try:
        return f"[{host}]" if ipaddress.ip_address(host).version == 6 else host
    except ValueError:
        return host


def certificate_names(cert: Path) -> list[str]:
    """The subjectAltName entries of a PEM certificate, as :func:`subject_alt_names` writes them."""
    text = _openssl("x509", "-in", str(cert), "-noout", "-ext", "subjectAltName").stdout
    line = text.splitlines()[-1] if "Alternative Name" in text else ""
    out = []
    for entry in (e.strip() for e in line.split(",") if e.strip()):
        kind, _, value = entry.partition(":")
        out.append(f"IP:{ipaddress.ip_address(value)}" if kind == "IP Address" else entry)
    return out


def _valid_for(cert: Path, seconds: int) -> bool:
    proc = _openssl("x509", "-in", str(cert), "-noout", "-checkend", str(seconds), check=False)
    return proc.returncode == 0


def make_server_cert(ca_dir: Path, directory: Path, common_name: str, names: list[str], days: int) -> None:
    """``server.pem``/``server.key`` for ``names``, signed by the CA in ``ca_dir``."""
    with tempfile.TemporaryDirectory() as tmp:
        cnf = _openssl_config(Path(tmp), {
            "basicConstraints": "critical,CA:FALSE",
            "keyUsage": "critical,digitalSignature",
            "extendedKeyUsage": "serverAuth",
            "subjectAltName": ",".join(names),
        })
        key, csr, pem = Path(tmp) / "server.key", Path(tmp) / "server.csr", Path(tmp) / "server.pem"
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={common_name}", "-config", str(cnf))
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_dir / "ca.pem"),
                 "-CAkey", str(ca_dir / "ca.key"), "-set_serial", "0x" + secrets.token_hex(16),
                 "-days", str(days), "-out", str(pem), "-extfile", str(cnf), "-extensions", "ext")
        _write(directory / "server.key", key.read_text(), secret=True)
        _write(directory / "server.pem", pem.read_text(), secret=False)


def read_dictionary(path: Path) -> dict[str, str]:
    """A zenoh usrpwd dictionary (lines ``user:password``); empty if the file is missing."""
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        user, sep, password = line.partition(":")
        if sep and user.strip():
            out[user.strip()] = password.strip()
    return out


def _dictionary(logins: dict[str, str]) -> str:
    return "".join(f"{user}:{password}\n" for user, password in logins.items())


def server_acl(robots: list[str]) -> dict[str, Any]:
    """The server router's ``access_control``: default deny; a robot may publish, declare
    liveliness tokens and answer queries only under ``sar/<robot>/**``, and query only the
    center's query keys and its own ``sar/center/ingest/<robot>``; the center's services may
    do everything.

    Each rule was found necessary by removing it (docs/deploy.md, "Access control"): without
    the egress ``declare_subscriber`` the robot's router never learns that the server wants
    its data, and without the egress ``liveliness_query`` a liveliness ``get`` at the center
    misses the robot's tokens. Nothing is allowed egress as ``put``.
    """
    center = f"{keys.ROOT}/{keys.CENTER}/**"
    # The center's query keys; ingest is added per robot (only its own key), so a robot cannot
    # deliver reports in another's name.
    queries = [keys.center(name) for name in keys.CENTER_QUERIES] + [keys.center("robots") + "/**"]
    rules: list[dict[str, Any]] = [
        {"id": "center-all", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ALL_MESSAGES, "key_exprs": ["**"]},
        {"id": "robot-queries-center", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": queries},
        {"id": "center-answers-robot", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_queryable", "reply"], "key_exprs": [center]},
        {"id": "server-subscriptions", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": [f"{keys.ROOT}/**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": CENTER_USER, "usernames": [CENTER_USER]}]
    policies: list[dict[str, Any]] = [
        {"id": CENTER_USER, "rules": ["center-all"], "subjects": [CENTER_USER]},
        {"id": "robots", "rules": ["robot-queries-center", "center-answers-robot", "server-subscriptions"],
         "subjects": list(robots)},
    ]
    for robot in robots:
        own = f"{keys.ROOT}/{robot}/**"
        rules += [
            {"id": f"{robot}-publishes", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "liveliness_token", "declare_queryable", "reply"], "key_exprs": [own]},
            {"id": f"{robot}-delivers", "permission": "allow", "flows": ["ingress"],
             "messages": ["query"], "key_exprs": [keys.center_ingest(robot)]},
            {"id": f"{robot}-is-queried", "permission": "allow", "flows": ["egress"],
             "messages": ["query", "liveliness_query"], "key_exprs": [own]},
        ]
        subjects.append({"id": robot, "usernames": [robot]})
        own_rules = [f"{robot}-publishes", f"{robot}-delivers", f"{robot}-is-queried"]
        policies.append({"id": robot, "rules": own_rules, "subjects": [robot]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def render(template: Path, values: dict[str, Any]) -> str:
    """The template with each ``$name`` replaced by ``values[name]`` as JSON (mappings
    spread over lines, indented as a top-level field)."""
    text = template.read_text()
    as_json = {k: json.dumps(v, indent=2).replace("\n", "\n  ") if isinstance(v, dict) else json.dumps(v)
               for k, v in values.items()}
    try:
        body = string.Template(text).substitute(as_json)
    except (KeyError, ValueError) as exc:
        raise CertsError(f"{template}: placeholder {exc} has no value") from None
    return f"// Made by `sarbot certs` from {template.name}: run it again rather than edit this file.\n{body}"


def _password(existing: dict[str, str], user: str) -> str:
    return existing.get(user) or secrets.token_urlsafe(24)


def generate(out: Path, robots: list[str], server_hosts: list[str], ports: Ports = Ports(),
             mount_dir: str | None = None, days: int = 365, templates: Path = TEMPLATES,
             force: bool = False) -> dict[str, Any]:
    """Make or update the bundle in ``out``; returns a summary (what was made, kept, revoked).

    ``mount_dir``: where each bundle folder is found at run time (``/etc/sarbot/secure`` in
    the containers); by default its own absolute path here.
    """
    if not robots:
        raise CertsError("give at least one robot id (--robots r1,r2)")
    for robot in robots:
        keys.check_id(robot)
    if not templates.is_dir():
        raise CertsError(f"templates not found at {templates} (use --templates)")
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    _write(out / ".gitignore", "# secrets: never commit\n*\n", secret=False)
    ca_dir, server_dir = out / "ca", out / "server"
    summary: dict[str, Any] = {"out": str(out), "made": [], "kept": []}

    fresh_ca = force or not ((ca_dir / "ca.pem").is_file() and (ca_dir / "ca.key").is_file())
    if fresh_ca:
        make_ca(ca_dir, days)
    summary["made" if fresh_ca else "kept"].append("ca")
    names = subject_alt_names(server_hosts)
    primary = server_hosts[0] if server_hosts else "localhost"
    cert = server_dir / "server.pem"
    renew = (fresh_ca or not cert.is_file() or not (server_dir / "server.key").is_file()
             or certificate_names(cert) != names or not _valid_for(cert, RENEW_BEFORE_S))
    if renew:
        make_server_cert(ca_dir, server_dir, primary, names, days)
    summary["made" if renew else "kept"].append("server certificate")
    summary["names"] = names

    def at_runtime(bundle: Path, name: str) -> str:
        return f"{mount_dir.rstrip('/')}/{name}" if mount_dir else str(bundle / name)

    old = read_dictionary(server_dir / "usrpwd.txt")
    logins = {user: _password(old, user) for user in [CENTER_USER, *robots]}
    summary["revoked"] = sorted(set(old) - set(logins))
    _write(server_dir / "usrpwd.txt", _dictionary(logins), secret=True)
    _write(server_dir / "server-router.json5", render(templates / "server-router.json5", {
        "tls_listen": f"tls/0.0.0.0:{ports.tls}",
        "internal_listen": f"tcp/0.0.0.0:{ports.internal}",
        "private_key": at_runtime(server_dir, "server.key"),
        "certificate": at_runtime(server_dir, "server.pem"),
        "dictionary_file": at_runtime(server_dir, "usrpwd.txt"),
        "access_control": server_acl(robots),
    }), secret=False)
    _write(server_dir / "center-service.json5", render(templates / "service.json5", {
        "connect": f"tcp/127.0.0.1:{ports.internal}", "user": CENTER_USER,
        "password": logins[CENTER_USER],
    }), secret=True)

    for robot in robots:
        bundle = out / "robots" / robot
        _write(bundle / "ca.pem", (ca_dir / "ca.pem").read_text(), secret=False)
        local = _password(read_dictionary(bundle / "local-usrpwd.txt"), LOCAL_USER)
        _write(bundle / "local-usrpwd.txt", _dictionary({LOCAL_USER: local}), secret=True)
        _write(bundle / "robot-router.json5", render(templates / "robot-router.json5", {
            "connect": f"tls/{endpoint_host(primary)}:{ports.tls}",
            "local_listen": f"tcp/0.0.0.0:{ports.robot}",
            "root_ca": at_runtime(bundle, "ca.pem"),
            "user": robot, "password": logins[robot],
            "dictionary_file": at_runtime(bundle, "local-usrpwd.txt"),
        }), secret=True)
        _write(bundle / "robot-service.json5", render(templates / "service.json5", {
            "connect": f"tcp/127.0.0.1:{ports.robot}", "user": LOCAL_USER, "password": local,
        }), secret=True)
    summary["robots"] = list(robots)
    return summary


def _split(values: list[str]) -> list[str]:
    return [p.strip() for v in values for p in v.split(",") if p.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot certs", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="bundle folder (made or updated)")
    p.add_argument("--robots", action="append", required=True, help="robot ids (comma-separated)")
    p.add_argument("--server-host", action="append", default=[],
                   help="name or address robots use to reach the server (repeat or comma-separate); "
                        "the first one goes into the robots' connect endpoint")
    p.add_argument("--tls-port", type=int, default=Ports.tls, help="server TLS port for robots")
    p.add_argument("--internal-port", type=int, default=Ports.internal,
                   help="server plain-TCP port for the center's services")
    p.add_argument("--robot-port", type=int, default=Ports.robot, help="robot router port")
    p.add_argument("--mount-dir", help="where each bundle is mounted at run time "
                                       "(docker-compose: /etc/sarbot/secure); default: where it is")
    p.add_argument("--days", type=int, default=365, help="certificate validity")
    p.add_argument("--templates", type=Path, default=TEMPLATES, help="folder of the JSON5 templates")
    p.add_argument("--force", action="store_true", help="make a new CA and server certificate")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)
    try:
        summary = generate(
            args.out, _split(args.robots), _split(args.server_host),
            Ports(args.tls_port, args.internal_port, args.robot_port), args.mount_dir, args.days,
            args.templates, args.force,
        )
    except (CertsError, keys.InvalidKey) as exc:
        print(f"sarbot certs: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"bundle in {summary['out']}: made {', '.join(summary['made']) or 'nothing new'}; "
          f"kept {', '.join(summary['kept']) or 'nothing'}")
    print(f"server certificate names: {', '.join(summary['names'])}")
    print(f"copy {summary['out']}/server to the server and {summary['out']}/robots/<id> to each robot "
          f"({', '.join(summary['robots'])}); keep {summary['out']}/ca offline")
    if summary["revoked"]:
        print(f"logins revoked: {', '.join(summary['revoked'])}")
    return 0
