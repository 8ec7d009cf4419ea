"""Access control for a rig on a shared LAN: certificates, passwords and Zenoh configs.

``freezeframe security init --dir DIR`` writes everything a rig needs to run with Zenoh's TLS
transport (encrypted links, the host's router proves who it is with a certificate signed by the
rig's own CA), user/password authentication on the router (``transport/auth/usrpwd``) and an
access-control block (``access_control``) on the router that lets each node do only what its role
needs. Every node then starts with ``--zenoh-config DIR/<node>.json5``.

Written files (keys and passwords 0600):

    ca.pem, ca-key.pem          the rig's certificate authority (keep ca-key.pem off the rig)
    router.pem, router-key.pem  the host's router certificate (SAN: localhost, 127.0.0.1, --host ...)
    users.txt                   the router's password dictionary, ``user:password`` per line
    host.json5                  the host (router): TLS listener, dictionary, access control
    camera-<id>.json5           one per camera: username <id>, may publish only its own keys
    web.json5                   the web gateway: its browser cameras ``web-*`` only
    worker.json5                geometry / texture / renderer workers
    operator.json5              ``freezeframe shoot`` and other tools

Client configs embed the CA certificate (``root_ca_certificate_base64``) so one file is all a
camera needs. What each role may do (router side; anything not listed is denied):

    camera <id>  put   shot/*/frame/<id>, shot/*/clip/<id>, sync/<id>, preview/<id>, settings/<id>, shot/*/status
                 sub   cmd/shoot, cmd/camera-settings, cmd/preview-request, shot/*/ack/<id>, shot/*/clip-ack/<id>,
                       alive/host/*
                 query clock   token alive/camera/<id>
    web          the same for every camera id web-* (Zenoh spells it ``web-$*``), tokens alive/web/* and
                 alive/camera/web-*; also sub shot/*/ack/* (delivered: web-* only), shot/*/result and
                 query store/*/bullet_time.mp4 (the video it shows on the phones)
    worker       put   shot/*/geometry, shot/*/texture/*, shot/*/depth/* (to the host alone), shot/*/result,
                       shot/*/status
                 sub   shot/*/ready, shot/*/geometry, shot/*/texture/*, shot/*/status, work/texture/*,
                       cmd/render-request
                 query store/**   tokens alive/{geometry,texture,renderer}/*
    operator     put   cmd/shoot-request, cmd/camera-settings, cmd/preview-request, cmd/render-request
                 sub   sync/*, preview/*, settings/*, cmd/shoot, shot/*/ready|result|status
                 query store/**, store-list, alive/** (liveliness)   token alive/tool/*
                 (``freezeframe shoot`` and the web gateway's console, logged in with this password)

No role may subscribe to ``shot/*/frame/*``: frames go to the host alone, and workers read them
from the host's store. A node without a password (or with a wrong one) cannot open a session at
all, and without the CA it cannot complete the TLS handshake.
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
import os
import secrets
import socket
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from nodes.runtime.options import DEFAULT_PORT
from protocol.ids import check_id
from protocol.keys import Keys

CERT_DAYS = 825
ROLE_USERS = ("web", "worker", "operator")


class SecurityError(ValueError):
    """The security files cannot be written as asked."""


# --- certificates ------------------------------------------------------------------------

def _key_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def build_certificate(common_name: str, names: list[str] = (), issuer: tuple | None = None, ca: bool = False,
                      server_auth: bool = False, days: int = CERT_DAYS):
    """The one certificate builder: ``(key, cert)``, an EC P-256 key and its X.509 certificate.

    Args:
        common_name: the subject's CN.
        names: DNS names or IPs for the SubjectAlternativeName (none: no SAN).
        issuer: ``(ca_key, ca_cert)`` that signs it; None: self-signed.
        ca: a certificate authority (may sign certificates, not be a server).
        server_auth: marked for TLS server use (ExtendedKeyUsage).
        days: validity from now; it starts a day ago, so a device whose clock is behind accepts it.
    """
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    signer_key, issuer_name = (key, subject) if issuer is None else (issuer[0], issuer[1].subject)
    now = dt.datetime.now(dt.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer_name).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(days=1)).not_valid_after(now + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True))
    if ca:
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
            key_encipherment=False, data_encipherment=False, key_agreement=False, encipher_only=False,
            decipher_only=False), critical=True)
    if names:
        alt = []
        for n in dict.fromkeys(names):
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(n)))
            except ValueError:
                alt.append(x509.DNSName(n))
        builder = builder.add_extension(x509.SubjectAlternativeName(alt), critical=False)
    if server_auth:
        builder = builder.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
    return key, builder.sign(signer_key, hashes.SHA256())


def make_ca(common_name: str, days: int = CERT_DAYS):
    """The rig's certificate authority: ``(key, cert)``, self-signed."""
    return build_certificate(common_name, ca=True, days=days)


def make_server_cert(ca_key, ca_cert, names: list[str], days: int = CERT_DAYS):
    """A TLS server certificate for the router, signed by the rig's CA, valid for every DNS name or IP in ``names``."""
    if not names:
        raise SecurityError("the router certificate needs at least one host name or IP")
    return build_certificate(names[0], names, issuer=(ca_key, ca_cert), server_auth=True, days=days)


def ensure_self_signed(folder: Path, hosts: list[str], common_name: str) -> tuple[Path, Path, bool]:
    """``(cert.pem, key.pem, made)`` in ``folder``: kept when they cover ``hosts``, else made anew
    (self-signed, valid for ``hosts``, localhost, 127.0.0.1 and this machine's name).

    Raises:
        SecurityError: an existing certificate cannot be read (the message says to delete it).
    """
    cert_path, key_path = Path(folder) / "cert.pem", Path(folder) / "key.pem"
    if cert_path.exists() and key_path.exists():
        try:
            san = x509.load_pem_x509_certificate(cert_path.read_bytes()).extensions.get_extension_for_class(
                x509.SubjectAlternativeName).value
        except (ValueError, x509.ExtensionNotFound) as exc:
            raise SecurityError(f"cannot read the certificate {cert_path}: {exc}; delete it to make a new one") from None
        covered = {str(v) for v in san.get_values_for_type(x509.IPAddress)} | set(san.get_values_for_type(x509.DNSName))
        if all(h in covered for h in hosts):
            return cert_path, key_path, False
    key, cert = build_certificate(common_name, [*hosts, "localhost", "127.0.0.1", socket.gethostname()])
    Path(folder).mkdir(parents=True, exist_ok=True)
    _write(key_path, _key_pem(key), private=True)
    _write(cert_path, _cert_pem(cert))
    return cert_path, key_path, True


# --- access control ------------------------------------------------------------------------

def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def _role_rules(prefix: str, keys: Keys, cam_pattern: str, tokens: list[str]) -> list[dict]:
    """Allow rules of a camera-like node publishing as ``cam_pattern`` (an id or ``web-*``)."""
    r = keys.root
    console_cmds = [keys.camera_settings, keys.preview_request]  # the console's requests to every camera
    acks = [f"{r}/shot/*/ack/{cam_pattern}", f"{r}/shot/*/clip-ack/{cam_pattern}"]  # of its frames and clips
    return [
        _rule(f"{prefix}-put", ["put"], ["ingress"],
              [f"{r}/shot/*/frame/{cam_pattern}", f"{r}/shot/*/clip/{cam_pattern}", f"{r}/sync/{cam_pattern}",
               f"{r}/preview/{cam_pattern}", f"{r}/settings/{cam_pattern}", f"{r}/shot/*/status"]),
        _rule(f"{prefix}-sub", ["declare_subscriber"], ["ingress"], [f"{r}/cmd/shoot", *acks, *console_cmds]),
        _rule(f"{prefix}-recv", ["put"], ["egress"], [f"{r}/cmd/shoot", *acks, *console_cmds]),
        _rule(f"{prefix}-clock", ["query"], ["ingress"], [f"{r}/clock"]),
        _rule(f"{prefix}-clock-reply", ["reply"], ["egress"], [f"{r}/clock"]),
        _rule(f"{prefix}-token", ["liveliness_token"], ["ingress"], tokens),
        _rule(f"{prefix}-host-watch", ["declare_liveliness_subscriber"], ["ingress"], [f"{r}/alive/host/*"]),
        _rule(f"{prefix}-host-token", ["liveliness_token"], ["egress"], [f"{r}/alive/host/*"]),
    ]


def access_control(rig: str, cameras: list[str]) -> dict:
    """The router's ``access_control`` block: default deny, one policy per user (see the module doc)."""
    keys = Keys(rig)
    r = keys.root
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def add(user: str, user_rules: list[dict]) -> None:
        rules.extend(user_rules)
        subjects.append({"id": f"user-{user}", "usernames": [user]})
        policies.append({"id": f"policy-{user}", "rules": [x["id"] for x in user_rules], "subjects": [f"user-{user}"]})

    # Every client learns where subscribers and queryables are (declarations carry no data).
    common = [_rule("{u}-decl", ["declare_subscriber", "declare_queryable"], ["egress"], [f"{r}/**"])]

    def with_common(user: str, user_rules: list[dict]) -> list[dict]:
        return user_rules + [{**c, "id": c["id"].format(u=user)} for c in common]

    for cam in cameras:
        check_id(cam, "camera id")
        add(cam, with_common(cam, _role_rules(f"cam-{cam}", keys, cam, [f"{r}/alive/camera/{cam}"])))
    web_tokens = [f"{r}/alive/web/*", f"{r}/alive/camera/web-$*"]
    add("web", with_common("web", _role_rules("web", keys, "web-$*", web_tokens) + [
        # acks carry no photo: it may listen to all of them, but only its own cameras' are delivered
        _rule("web-ack-sub", ["declare_subscriber"], ["ingress"], [f"{r}/shot/*/ack/*"]),
        # the finished video, to show it on the phones it serves
        _rule("web-result-sub", ["declare_subscriber"], ["ingress"], [f"{r}/shot/*/result"]),
        _rule("web-result-recv", ["put"], ["egress"], [f"{r}/shot/*/result"]),
        _rule("web-video", ["query"], ["ingress"], [f"{r}/store/*/bullet_time.mp4"]),
        _rule("web-video-reply", ["reply"], ["egress"], [f"{r}/store/*/bullet_time.mp4"]),
    ]))
    add("worker", with_common("worker", [
        _rule("worker-put", ["put"], ["ingress"],
              [f"{r}/shot/*/geometry", f"{r}/shot/*/texture/*", f"{r}/shot/*/depth/*", f"{r}/shot/*/result",
               f"{r}/shot/*/status"]),
        _rule("worker-sub", ["declare_subscriber"], ["ingress"],
              [f"{r}/shot/*/ready", f"{r}/shot/*/geometry", f"{r}/shot/*/texture/*", f"{r}/shot/*/result",
               f"{r}/shot/*/status", f"{r}/work/texture/*", keys.render_request]),
        _rule("worker-recv", ["put"], ["egress"],
              [f"{r}/shot/*/ready", f"{r}/shot/*/geometry", f"{r}/shot/*/texture/*", f"{r}/shot/*/result",
               f"{r}/shot/*/status", f"{r}/work/texture/*", keys.render_request]),
        _rule("worker-store", ["query"], ["ingress"], [f"{r}/store/**"]),
        _rule("worker-store-reply", ["reply"], ["egress"], [f"{r}/store/**"]),
        _rule("worker-token", ["liveliness_token"], ["ingress"],
              [f"{r}/alive/geometry/*", f"{r}/alive/texture/*", f"{r}/alive/renderer/*"]),
    ]))
    # status, sync, previews and the cameras' settings answers (the console's tiles)
    operator_reads = [f"{r}/sync/*", f"{r}/cmd/shoot", f"{r}/shot/*/ready", f"{r}/shot/*/result", f"{r}/shot/*/status",
                      f"{r}/preview/*", keys.settings_all]
    add("operator", with_common("operator", [
        _rule("operator-put", ["put"], ["ingress"], [f"{r}/cmd/shoot-request", keys.camera_settings,
                                                     keys.preview_request, keys.render_request]),
        _rule("operator-sub", ["declare_subscriber"], ["ingress"], operator_reads),
        _rule("operator-recv", ["put"], ["egress"], operator_reads),
        _rule("operator-store", ["query"], ["ingress"], [f"{r}/store/**", keys.store_list]),
        _rule("operator-store-reply", ["reply"], ["egress"], [f"{r}/store/**", keys.store_list]),
        _rule("operator-alive", ["liveliness_query", "declare_liveliness_subscriber"], ["ingress"], [f"{r}/alive/**"]),
        _rule("operator-alive-reply", ["liveliness_token", "reply"], ["egress"], [f"{r}/alive/**"]),
        _rule("operator-token", ["liveliness_token"], ["ingress"], [f"{r}/alive/tool/*"]),
    ]))
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --- configs -------------------------------------------------------------------------------

@dataclass
class RigSecurity:
    """Where ``write_rig_security`` put things."""

    dir: Path
    host_config: Path
    camera_configs: dict[str, Path]
    role_configs: dict[str, Path]   # web, worker, operator
    users: dict[str, str]           # user -> password
    endpoint: str                   # what clients connect to


def _write(path: Path, data: bytes, private: bool = False) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _dump(obj: dict) -> bytes:
    return (json.dumps(obj, indent=2) + "\n").encode()


def client_config(endpoint: str, user: str, password: str, ca_pem: bytes) -> dict:
    """A client node's Zenoh config: TLS to the router (CA embedded), username and password."""
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"root_ca_certificate_base64": base64.b64encode(ca_pem).decode()}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }


def host_config(listen: str, d: Path, rig: str, cameras: list[str]) -> dict:
    """The host's (router's) Zenoh config: TLS listener only, password dictionary, access control."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"listen_certificate": str(d / "router.pem"),
                             "listen_private_key": str(d / "router-key.pem")}},
            "auth": {"usrpwd": {"dictionary_file": str(d / "users.txt")}},
        },
        "access_control": access_control(rig, cameras),
    }


def write_rig_security(d: Path, rig: str, cameras: list[str], hosts: list[str] | None = None,
                       port: int = DEFAULT_PORT, connect_host: str | None = None, force: bool = False) -> RigSecurity:
    """Generate the CA, router certificate, passwords and every node's Zenoh config into ``d``.

    Args:
        d: output folder (created).
        rig: rig id (the ACL's key prefix ``ff/<rig>/``).
        cameras: camera ids; each gets a username and a config that may publish only its own keys.
        hosts: the host's LAN names / IPs for the certificate (``localhost`` and ``127.0.0.1`` are added).
        port: the router's TLS port.
        connect_host: the name or IP clients connect to (default: the first of ``hosts``, else localhost);
            it must be one of the certificate's names.
        force: overwrite an existing CA.
    """
    check_id(rig, "rig id")
    for cam in cameras:
        check_id(cam, "camera id")
        if cam in ROLE_USERS:
            raise SecurityError(f"camera id {cam!r} is reserved for a role user")
    if len(set(cameras)) != len(cameras):
        raise SecurityError("camera ids repeat")
    d = Path(d).resolve()
    d.mkdir(parents=True, exist_ok=True)
    if (d / "ca-key.pem").exists() and not force:
        raise SecurityError(f"{d} already holds a rig CA; pass --force to replace it "
                            "(every node then needs its new config)")
    names = list(dict.fromkeys([*(hosts or []), "localhost", "127.0.0.1"]))
    connect_host = connect_host or names[0]
    if connect_host not in names:
        raise SecurityError(f"--connect-host {connect_host} is not among the certificate's names {names}")

    ca_key, ca_cert = make_ca(f"freezeframe rig {rig} CA")
    srv_key, srv_cert = make_server_cert(ca_key, ca_cert, names)
    ca_pem = _cert_pem(ca_cert)
    _write(d / "ca.pem", ca_pem)
    _write(d / "ca-key.pem", _key_pem(ca_key), private=True)
    _write(d / "router.pem", _cert_pem(srv_cert))
    _write(d / "router-key.pem", _key_pem(srv_key), private=True)

    users = {u: secrets.token_urlsafe(18) for u in [*cameras, *ROLE_USERS]}
    _write(d / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items()).encode(), private=True)

    host_addr = f"[{connect_host}]" if ":" in connect_host else connect_host
    endpoint = f"tls/{host_addr}:{port}"
    host_path = d / "host.json5"
    _write(host_path, _dump(host_config(f"tls/0.0.0.0:{port}", d, rig, cameras)), private=True)
    cam_paths = {}
    for cam in cameras:
        cam_paths[cam] = d / f"camera-{cam}.json5"
        _write(cam_paths[cam], _dump(client_config(endpoint, cam, users[cam], ca_pem)), private=True)
    role_paths = {}
    for role in ROLE_USERS:
        role_paths[role] = d / f"{role}.json5"
        _write(role_paths[role], _dump(client_config(endpoint, role, users[role], ca_pem)), private=True)
    return RigSecurity(d, host_path, cam_paths, role_paths, users, endpoint)


@dataclass(frozen=True, kw_only=True)
class SecurityInitConfig:
    """``freezeframe security init``."""

    dir: str                          # output folder
    rig: str = "rig"
    cameras: str = "8"                # a count (cam00..) or comma-separated ids
    host: tuple[str, ...] = ()        # the host's LAN names or IPs for its certificate
    connect_host: str | None = None   # the name or IP the nodes connect to (default: the first host)
    port: int = DEFAULT_PORT
    force: bool = False


def init_main(config: SecurityInitConfig) -> int:
    """Write the rig's security files and say how each node starts with them."""
    sec = write_rig_security(Path(config.dir), config.rig, parse_cameras(config.cameras), hosts=list(config.host),
                             port=config.port, connect_host=config.connect_host, force=config.force)
    print(f"rig {config.rig}: CA, router certificate and Zenoh configs written to {sec.dir}")
    print(f"clients connect to {sec.endpoint}")
    print(f"host:     freezeframe host --zenoh-config {sec.host_config}")
    for cam, path in sec.camera_configs.items():
        print(f"camera:   freezeframe camera --id {cam} --zenoh-config {path}")
    for role, path in sec.role_configs.items():
        print(f"{role + ':':9s} --zenoh-config {path}")
    print(f"keep {sec.dir / 'ca-key.pem'} off the rig; each camera needs only its own camera-<id>.json5")
    return 0


def parse_cameras(spec: str) -> list[str]:
    """``6`` -> cam00..cam05; ``a,b,c`` -> those ids."""
    spec = spec.strip()
    if spec.isdigit():
        n = int(spec)
        if not 1 <= n <= 256:
            raise SecurityError("--cameras N: N must be 1..256")
        return [f"cam{i:02d}" for i in range(n)]
    cams = [c.strip() for c in spec.split(",") if c.strip()]
    if not cams:
        raise SecurityError("--cameras: give a count or comma-separated ids")
    return cams
