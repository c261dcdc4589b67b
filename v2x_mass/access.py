"""Who may say what on a run's keys: Zenoh identities (usrpwd) and access-control rules.

The first line of defence sits in the router itself (Zenoh `transport/auth/usrpwd` and
`access_control`, default deny); the signed envelopes (`v2x_mass.security`) are the second.

Identities of a run, created with its keys (`v2x-mass keys create`, or `run`'s temporary keys):

    agent-<k>   one per agent process, k its first vehicle; may publish its own vehicles' V2V
                keys (`v2x/<run>/cell/*/<v>/*`), their ready keys, its command batch and report
                (`world/command/<k>`, `world/report/<k>`) and its vehicles' liveliness tokens
    recorder    read-only: subscribes to everything, publishes nothing
    router      a relay router of another host (trusted infrastructure: it forwards anything of
                the run, and enforces the same rules on its own clients)

Zenoh's usrpwd authenticates the side that opens a link to the side that accepts it, not back:
a relay router cannot tell the world's router by its user name. The world's router has a fixed
Zenoh id (`world_zid` in access.json) and a relay grants the relay rights to that id; relays
connect to the world's router (a star), whose id they trust only after it accepted their
credentials. On tls/ links (`v2x_mass.tls`: mutual TLS, a certificate per identity) both sides
authenticate: a router whose endpoints are all TLS requires the certificate's common name and
the user name together, and a relay trusts the world's router by its certificate.

The world's session is the router of its host, so its own publications (sensing, episode
control) are local to it; no client may publish on `world/sense` or `world/control`. Every
client may subscribe to the run's keys and receive what is published there.

Files (in the keys folder; passwords random, 128 bits, files mode 0600):

    access.json               the run and each agent identity's vehicles (the router's rules)
    zenoh-users.txt           the router's usrpwd dictionary (user:password per line)
    identity-<name>.json      one identity's user name and password (what a client presents)
    tls-*                     the run's TLS CA and each identity's certificate (`v2x_mass.tls`)
"""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass, replace
from pathlib import Path

from . import keyspace, tls
from .errors import UserError

ACCESS_FILE = "access.json"
# what one key may carry into a router per session: a V2V key has one message per tick, a
# command key one batch per tick, and a signed lockstep tick takes more than 0.5 ms even with
# one vehicle (sensing signed, two hops, a core's tick, a command signed and verified), so
# 2 kHz is above any run, and a flood from an admitted identity reaches its receivers at this
# rate, not at ~10^5 per second
MAX_KEY_RATE_HZ = 2000.0
USERS_FILE = "zenoh-users.txt"
RECORDER = "recorder"
ROUTER = "router"


class AccessError(UserError, ValueError):
    """Missing or corrupt identity files (one clear line for the user)."""


def agent_name(vehicles) -> str:
    """The identity of the agent process hosting `vehicles` (named by its first vehicle, as its
    command batch's key is)."""
    return f"agent-{min(vehicles)}"


@dataclass(frozen=True)
class Identity:
    """What a client presents to the router."""

    user: str
    password: str
    tls: tls.TlsFiles | None = None     # its certificate, for tls/ endpoints


@dataclass(frozen=True)
class Access:
    """A run's access rules: the run id and each agent identity's vehicles."""

    run: str
    agents: dict[str, tuple[int, ...]]      # identity name -> its vehicles
    folder: Path
    world_zid: str                          # the Zenoh id of the world's router (hex)
    relay: bool = False                     # the rules of a relay router (else the world's)
    tls: bool = False                       # the router's endpoints are all TLS
    upstream: tuple[str, ...] = ()          # a relay's connect endpoints (other relays' too)

    def on(self, listen, connect=()) -> "Access":
        """These rules for a router listening on `listen` (all tls/: certificates required) and
        connecting to `connect`."""
        return replace(self, tls=tls.all_tls(listen), upstream=tuple(connect))

    def relay_zid(self, endpoint: str) -> str:
        """The Zenoh id of the relay router listening on `endpoint`: derived from the run's
        world id and the endpoint, so that a relay connecting to another (a line of stretches)
        knows whom it reached, as every relay knows the world's router (`world_zid`)."""
        h = int.from_bytes(hashlib.sha256(f"{self.world_zid}|{endpoint}".encode()).digest()[:8],
                           "big")
        return f"{h >> 2 | 1 << 62:x}"

    @property
    def mechanism(self) -> str:
        """How the router authenticates its clients, in the run's document."""
        return "zenoh-mtls-usrpwd-acl" if self.tls else "zenoh-usrpwd-acl"

    def tls_files(self) -> tls.TlsFiles | None:
        """The router's own certificate: the world's, or a relay's."""
        return tls.files(self.folder, ROUTER if self.relay else tls.WORLD)

    @property
    def users_file(self) -> Path:
        return self.folder / USERS_FILE

    def hosts(self, sender: int) -> tuple[int, ...]:
        """The vehicles the agent process that publishes as `sender` may speak for."""
        return self.agents.get(f"agent-{sender}", ())

    def router_identity(self) -> Identity:
        return load_identity(self.folder, ROUTER)

    def acl(self) -> dict:
        """Zenoh's `access_control` block for this run (default deny)."""
        run = self.run
        everything = keyspace.everything(run)
        rules = [
            _rule("read", ["ingress", "egress"], ["declare_subscriber",
                                                  "declare_liveliness_subscriber",
                                                  "liveliness_query"], [everything]),
            _rule("deliver", ["egress"], ["put"], [everything]),
            _rule("deliver-alive", ["egress"], ["liveliness_token"],
                  [keyspace.alive(run, keyspace.ANY)]),
            _rule("relay", ["ingress", "egress"], ["put", "liveliness_token"], [everything]),
        ]
        # on an all-TLS router a subject is the certificate's common name AND the user name
        subjects = [{"id": name, "usernames": [name],
                     **({"cert_common_names": [name]} if self.tls else {})}
                    for name in (*self.agents, RECORDER, ROUTER)]
        trusted = [ROUTER]
        if self.relay:
            subjects.append({"id": "world-router", "zids": [self.world_zid]})
            subjects.append({"id": "world-router-tls", "cert_common_names": [tls.WORLD]})
            trusted += ["world-router", "world-router-tls"]
            ups = [self.relay_zid(e) for e in self.upstream]
            if ups:               # the relays this one connects to (a line of stretches)
                subjects.append({"id": "upstream-relays", "zids": ups})
                trusted.append("upstream-relays")
                if self.tls:
                    subjects.append({"id": "upstream-relays-tls",
                                     "cert_common_names": [ROUTER]})
                    trusted.append("upstream-relays-tls")
        policies = [{"rules": ["read", "deliver", "deliver-alive"],
                     "subjects": [s["id"] for s in subjects]},
                    {"rules": ["relay"], "subjects": trusted}]
        for name, vehicles in self.agents.items():
            first = min(vehicles)
            puts = [keyspace.v2v(run, v, keyspace.ANY) for v in vehicles]
            puts += [keyspace.world(run, "ready", v) for v in vehicles]
            puts += [keyspace.world(run, "command", first), keyspace.world(run, "report", first)]
            rules.append(_rule(f"put-{name}", ["ingress"], ["put"], puts))
            rules.append(_rule(f"alive-{name}", ["ingress"], ["liveliness_token"],
                               [keyspace.alive(run, v) for v in vehicles]))
            policies.append({"rules": [f"put-{name}", f"alive-{name}"], "subjects": [name]})
        return {"enabled": True, "default_permission": "deny", "rules": rules,
                "subjects": subjects, "policies": policies}

    def rate_limits(self) -> list:
        """Zenoh's `downsampling` block: each key a client may publish on, at most
        MAX_KEY_RATE_HZ messages per second into this router (a rule's budget is shared by the
        keys it matches, so one rule per key)."""
        from .messages import KEY_KINDS
        keys = []
        for vehicles in self.agents.values():
            keys += [keyspace.v2v(self.run, v, kind) for v in vehicles for kind in KEY_KINDS]
            keys += [keyspace.world(self.run, "command", min(vehicles)),
                     keyspace.world(self.run, "report", min(vehicles))]
        return [{"id": "per-key-rate", "flows": ["ingress"], "messages": ["put"],
                 "rules": [{"key_expr": k, "freq": MAX_KEY_RATE_HZ} for k in keys]}]


def _rule(rid: str, flows, messages, key_exprs) -> dict:
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(key_exprs)}


def write_access(out: Path, run: str, groups: list[list[int]]) -> None:
    """access.json, zenoh-users.txt and an identity file per agent group, the recorder and the
    relay router, and their TLS certificates (and the world router's), in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    names = [agent_name(g) for g in groups]
    if len(set(names)) != len(names) or len({v for g in groups for v in g}) != sum(map(len, groups)):
        raise AccessError("agent groups overlap: each vehicle belongs to one group")
    users = {name: secrets.token_hex(16) for name in (*names, RECORDER, ROUTER)}
    _private(out / ACCESS_FILE, json.dumps(
        {"run": run, "world_zid": f"{secrets.randbits(62) | 1 << 62:x}",   # no leading 0
         "agents": {n: sorted(g) for n, g in zip(names, groups)}}, indent=1))
    _private(out / USERS_FILE, "".join(f"{u}:{p}\n" for u, p in users.items()))
    for u, p in users.items():
        _private(out / f"identity-{u}.json", json.dumps({"user": u, "password": p}))
    tls.write_tls(out, [*users, tls.WORLD])


def _private(path: Path, text: str) -> None:
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_text(text)


def load_access(folder: Path, run: str | None = None) -> Access:
    """The run's access rules from a keys folder (`run`: the run they must be for; None: the
    folder's); AccessError names the file and the problem."""
    p = Path(folder) / ACCESS_FILE
    try:
        d = json.loads(p.read_text())
        agents = {str(n): tuple(int(v) for v in vs) for n, vs in d["agents"].items()}
        file_run = str(d["run"])
        zid = str(d["world_zid"])
        if zid.startswith("0") or int(zid, 16) <= 0:       # Zenoh refuses leading zeros
            raise ValueError(zid)
    except FileNotFoundError:
        raise AccessError(f"{p} not found (create the run's keys with `v2x-mass keys "
                          f"create`)") from None
    except (ValueError, KeyError, TypeError, AttributeError):
        raise AccessError(f"{p}: corrupt access file") from None
    if run is not None and file_run != run:
        raise AccessError(f"{p} is for run {file_run!r}, not {run!r}")
    if not (Path(folder) / USERS_FILE).is_file():
        raise AccessError(f"{Path(folder) / USERS_FILE} not found")
    return Access(file_run, agents, Path(folder), zid)


def load_identity(folder: Path, name: str) -> Identity:
    p = Path(folder) / f"identity-{name}.json"
    try:
        d = json.loads(p.read_text())
        return Identity(str(d["user"]), str(d["password"]), tls.files(folder, name))
    except FileNotFoundError:
        raise AccessError(f"{p} not found (no identity {name!r} in {folder}; `keys create "
                          f"--groups` names the agent processes)") from None
    except (ValueError, KeyError, TypeError):
        raise AccessError(f"{p}: corrupt identity file") from None


def zenoh_auth(config, identity: Identity | None = None, access: Access | None = None,
               listen=(), connect=()) -> None:
    """Insert a client's credentials (`identity`) and, for a router, its dictionary and the
    run's access rules (`access`) into a zenoh.Config; with tls/ endpoints, the certificate
    (a router's own: `Access.tls_files`; a client's: its identity's)."""
    if access is not None:
        tls.zenoh_tls(config, access.tls_files(), listen, connect,
                      "the relay router" if access.relay else "the world's router")
    else:
        tls.zenoh_tls(config, identity.tls if identity is not None else None, listen, connect,
                      identity.user if identity is not None else "an unauthenticated session")
    auth = {}
    if identity is not None:
        auth.update(user=identity.user, password=identity.password)
    if access is not None:
        auth["dictionary_file"] = str(access.users_file)
    if auth:
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if access is not None:
        config.insert_json5("access_control", json.dumps(access.acl()))
        config.insert_json5("downsampling", json.dumps(access.rate_limits()))
        if not access.relay:
            config.insert_json5("id", json.dumps(access.world_zid))
        elif listen:
            config.insert_json5("id", json.dumps(access.relay_zid(list(listen)[0])))
