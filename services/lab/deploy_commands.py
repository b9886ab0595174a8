"""Commands for putting the lab on its machines (deploy/README.md): `acl`, `certs`, `doctor`.
Light: the work happens in services/lab/acl.py, certs.py and doctor.py, imported in the handlers."""
from __future__ import annotations

import argparse

DOCTOR_ROLES = ("router", "planner", "camera", "robot-host", "operator")


def _acl(args: argparse.Namespace) -> int:
    from pathlib import Path

    from common.errors import UsageError
    from services.lab.acl import router_config_text
    from services.service import load_lab_for

    if not args.config:
        raise UsageError("--config LAB.toml is required: the ACL lists the lab file's robots")
    lab = load_lab_for(args.config)
    text = router_config_text(lab, sim=args.sim, source=Path(args.config).name)
    if args.out:
        try:
            Path(args.out).write_text(text)
        except OSError as exc:
            raise UsageError(f"--out {args.out}: cannot write ({exc.strerror})") from None
        print(f"covfleet acl: wrote {args.out}")
    else:
        print(text, end="")
    return 0


def _certs(args: argparse.Namespace) -> int:
    from common.errors import UsageError
    from services.lab.certs import make_certs
    from services.service import load_lab_for

    if not args.config:
        raise UsageError("--config LAB.toml is required: certificates are issued for the lab file's roles")
    lab = load_lab_for(args.config)
    res = make_certs(lab, args.out, sim=args.sim, extra_names=args.name, days=args.days, renew=args.renew)  # CertError: exit 2
    if res.ca_created:
        print(f"covfleet certs: new CA {args.out}/ca.pem (keep {args.out}/ca.key offline: it can mint any role)")
    for role in res.issued:
        print(f"covfleet certs: issued {args.out}/{role}.pem (CN={role})")
    if res.kept:
        print(f"covfleet certs: kept {', '.join(res.kept)} (--renew re-issues them)")
    print(f"covfleet certs: the router's certificate names {', '.join(res.router_names)}")
    return 0


def _doctor(args: argparse.Namespace) -> int:
    from services.lab.doctor import run_doctor

    return run_doctor(args.config, args.role, robot=args.robot, timeout=args.timeout, user=args.user)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("acl", help="write the router's Zenoh config (mTLS + ACL) from the lab file",
                              description="The router's JSON5 (network.router_config_file): every role may "
                                          "subscribe; the planner publishes targets and cells, the tracker "
                                          "poses and camera data, each bridge its own robot's cmd and state, "
                                          "the operator the e-stop; anyone else nothing.")
    p.add_argument("--config", metavar="LAB.toml", help="the lab file (its robots and name)")
    p.add_argument("--out", metavar="FILE", help="write here (default: print)")
    p.add_argument("--sim", action="store_true", help="also the loopback lab's simulator role (never on a real lab)")
    p.set_defaults(func=_acl)

    p = subparsers.add_parser("certs", help="make the lab's CA and one certificate per role",
                              description="DIR/ca.pem, ca.key (made once) and DIR/<role>.pem/.key for router, "
                                          "planner, tracker, recorder, operator and bridge-<id> per robot. "
                                          "Existing role certificates are kept (so adding a robot issues one).")
    p.add_argument("--config", metavar="LAB.toml", help="the lab file (roles, and the router's tls/ host names)")
    p.add_argument("--out", metavar="DIR", default="certs", help="output folder (default ./certs)")
    p.add_argument("--name", action="append", metavar="HOST",
                   help="another name or address of the router for its certificate (repeatable)")
    p.add_argument("--days", type=int, default=825, help="validity of the role certificates (default 825)")
    p.add_argument("--renew", action="store_true", help="re-issue every role certificate (the CA is kept)")
    p.add_argument("--sim", action="store_true", help="also a `sim` certificate (loopback lab only)")
    p.set_defaults(func=_certs)

    p = subparsers.add_parser("doctor", help="check this machine's install for its role; exit 1 if anything is wrong",
                              description="Python and package versions, OpenCV's ArUco API, the serial port or "
                                          "camera and their permissions, the lab file, the router reachable "
                                          "with the configured TLS, and the clock offset to the router.")
    p.add_argument("--config", metavar="LAB.toml", default="/etc/covfleet/lab.toml",
                   help="the lab file (default /etc/covfleet/lab.toml)")
    p.add_argument("--role", required=True, choices=DOCTOR_ROLES, help="this machine's role")
    p.add_argument("--robot", action="append", metavar="ID",
                   help="robot-host: the robots this host drives (default: every robot of the lab file)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the router (default 3)")
    p.add_argument("--user", help="check device and file permissions for this user (default covfleet, the units' user)")
    p.set_defaults(func=_doctor)
