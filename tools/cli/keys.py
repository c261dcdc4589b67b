"""`v2x-mass keys create | inspect`: a run's authority key, vehicle keys and certificates, and
its Zenoh identities."""

from __future__ import annotations

import json

from v2x_mass.tools.cli.common import _Parser, _seconds, _vehicles
from v2x_mass.tools.exits import CliError


def add_parser(sub, name: str) -> None:
    ks = sub.add_parser(name, help="create and inspect run keys and vehicle certificates",
                        description="A run authority key signs one certificate per vehicle.")
    ksub = ks.add_subparsers(dest="keys_command", metavar="ACTION", parser_class=_Parser)
    kc = ksub.add_parser("create", help="authority key plus a key and certificate per vehicle")
    kc.add_argument("--out", required=True)
    kc.add_argument("--run", required=True)
    kc.add_argument("--vehicles", required=True, help="e.g. 0-10")
    kc.add_argument("--groups", default=None, metavar="LIST",
                    help="the agent processes' vehicles, e.g. '0-4;5-10' (one Zenoh identity "
                         "per process, allowed to publish only its vehicles' keys; default: one "
                         "process per vehicle)")
    kc.add_argument("--validity", type=_seconds, default=24 * 3600.0,
                    help="certificate validity in seconds (default 86400, one day)")
    kc.add_argument("--force", action="store_true",
                    help="replace an existing authority key in --out (default: refuse)")
    ki = ksub.add_parser("inspect", help="what key or certificate files hold")
    ki.add_argument("files", nargs="+")
    ki.add_argument("--json", action="store_true")


def main(args) -> int:
    from pathlib import Path

    from v2x_mass import security
    if args.keys_command == "create":
        if (Path(args.out) / "authority.key").exists() and not args.force:
            raise CliError(f"{args.out} already holds an authority key; certificates issued by "
                           "it would stop verifying. Use another --out, or --force to replace it")
        from v2x_mass import access
        vehicles = _vehicles(args.vehicles)
        groups = ([_vehicles(g) for g in args.groups.split(";") if g.strip()] if args.groups
                  else [[v] for v in vehicles])
        if sorted(v for g in groups for v in g) != vehicles:
            raise CliError(f"--groups {args.groups!r} must hold each of --vehicles "
                           f"{args.vehicles!r} exactly once")
        security.write_keys(Path(args.out), args.run, vehicles, args.validity)
        access.write_access(Path(args.out), args.run, groups)
        print(f"wrote the authority key, {len(vehicles)} vehicle keys and certificates and "
              f"{len(groups) + 2} Zenoh identities ({len(groups)} agent processes, the recorder, "
              f"the relay router) with their TLS certificates (and the world router's) to "
              f"{args.out}")
        return 0
    if args.keys_command == "inspect":
        docs = [security.describe(Path(f)) for f in args.files]
        print(json.dumps(docs) if args.json else "\n".join(_in_words(d) for d in docs))
        return 0
    raise CliError("v2x-mass keys: choose create or inspect")


def _in_words(d: dict) -> str:
    """One line per file of `keys inspect` (the --json document has every field)."""
    import time

    from v2x_mass import security

    def utc(t: float) -> str:
        return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t))
    kind = d["type"]
    if kind in ("certificate", "TLS certificate"):
        who = (("the world" if d["vehicle"] == security.WORLD else f"vehicle {d['vehicle']}")
               + f", run {d['run']}") if kind == "certificate" else d["subject"]
        return (f"{d['file']}: {kind} of {who}, valid {utc(d['not_before'])} to "
                f"{utc(d['not_after'])} ({'EXPIRED or not yet valid' if d['expired'] else 'valid now'})")
    if "curve" in d:
        return (f"{d['file']}: {kind}, curve {d['curve']}"
                + ("" if d["usable"] else " (not usable: v2x-mass signs with P-256)"))
    return f"{d['file']}: {kind}" + (f" of {d['user']}" if "user" in d else "")
