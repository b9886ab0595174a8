"""`covfleet certs`: the lab's certificate authority and one certificate per role, from the lab file.

Roles are those of services/lab/acl.py (router, planner, tracker, recorder, operator,
bridge-<id> per robot; sim only with sim=True). The certificate's CN is the role: that is what
the router's ACL matches. The router's certificate also names every host the clients write
in their `tls/HOST:PORT` endpoints (subjectAltName), since clients verify it against HOST.

Uses the `openssl` command (EC P-256 keys, SHA-256), as deploy/make-certs.sh does. DIR/ca.key
is made once and kept: re-running after adding a robot issues only the new role, so the
machines already installed keep working; renew=True re-issues every role certificate.
"""
from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from common.errors import CovfleetError
from common.files.lab import LabConfig
from services.lab.acl import lab_roles

CA_DAYS = 3650


class CertError(CovfleetError, RuntimeError):
    """Certificates cannot be made; the message says why."""


@dataclass
class CertsResult:
    ca_created: bool
    issued: list[str]
    kept: list[str]
    router_names: list[str]


def router_names(lab: LabConfig, extra: list[str] | None = None) -> list[str]:
    """Hosts the router is reached at: every tls/ endpoint host of network.connect, plus `extra`
    (wildcard listen addresses such as 0.0.0.0 are not names a client connects to)."""
    names: list[str] = []
    for endpoint in [*lab.network.connect, *(extra or [])]:
        host = endpoint
        if "/" in endpoint:
            proto, _, address = endpoint.partition("/")
            if proto != "tls":
                continue
            host = address.split("?", 1)[0].split("#", 1)[0].rpartition(":")[0]
        host = host.strip("[]")
        if host and host not in ("0.0.0.0", "::") and host not in names:
            names.append(host)
    return names


def _san(names: list[str]) -> str:
    out = []
    for name in names:
        try:
            ipaddress.ip_address(name)
            out.append(f"IP:{name}")
        except ValueError:
            out.append(f"DNS:{name}")
    return ",".join(out)


def _openssl(*args: str) -> None:
    res = subprocess.run(["openssl", *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise CertError(f"openssl {args[0]} failed: {res.stderr.strip()}")


def make_certs(lab: LabConfig, out: str | Path, *, sim: bool = False, extra_names: list[str] | None = None,
               days: int = 825, renew: bool = False) -> CertsResult:
    """Make out/ca.pem (+ ca.key, once) and out/<role>.pem/.key for every role of the lab."""
    if shutil.which("openssl") is None:
        raise CertError("openssl is not installed (apt-get install openssl)")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CertError(f"--out {out}: cannot make the folder ({exc.strerror})") from None
    names = router_names(lab, extra_names)
    if not names:
        raise CertError("network.connect has no tls/HOST:PORT endpoint: the router's certificate would name "
                        "no host (use tls/ endpoints, or give --name HOST)")
    old_umask = os.umask(0o027)
    try:
        ca_pem, ca_key = out / "ca.pem", out / "ca.key"
        ca_created = not (ca_pem.is_file() and ca_key.is_file())
        if ca_created:
            _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(ca_key))
            _openssl("req", "-x509", "-new", "-key", str(ca_key), "-sha256", "-days", str(CA_DAYS),
                     "-subj", f"/O=covfleet/CN=covfleet {lab.name} CA",
                     "-addext", "basicConstraints=critical,CA:TRUE",
                     "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", str(ca_pem))
            ca_pem.chmod(0o644)
            ca_key.chmod(0o600)
        issued, kept = [], []
        with tempfile.TemporaryDirectory() as tmp:
            for role in lab_roles(lab, sim=sim):
                pem, key = out / f"{role}.pem", out / f"{role}.key"
                if pem.is_file() and key.is_file() and not renew and not ca_created:
                    kept.append(role)
                    continue
                san = f"DNS:{role}" + (f",{_san(names)}" if role == "router" else "")
                ext = Path(tmp) / f"{role}.cnf"
                ext.write_text("basicConstraints=critical,CA:FALSE\n"
                               "keyUsage=critical,digitalSignature,keyEncipherment\n"
                               "extendedKeyUsage=serverAuth,clientAuth\n"
                               f"subjectAltName={san}\n")
                csr = Path(tmp) / f"{role}.csr"
                _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(key))
                _openssl("req", "-new", "-key", str(key), "-subj", f"/O=covfleet/CN={role}", "-out", str(csr))
                _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key),
                         "-CAserial", str(Path(tmp) / "ca.srl"), "-CAcreateserial", "-days", str(days),
                         "-sha256", "-extfile", str(ext), "-out", str(pem))
                key.chmod(0o640)
                pem.chmod(0o644)
                issued.append(role)
    finally:
        os.umask(old_umask)
    return CertsResult(ca_created, issued, kept, names)
