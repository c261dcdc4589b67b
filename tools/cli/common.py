"""What the commands' parsers share: the parser class, argument types, the arguments several
commands take, and the help of shared flags (`_document`)."""

from __future__ import annotations

import argparse

from v2x_mass.tools.exits import CliError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump; main prefixes "v2x-mass: error:"
        command = self.prog.removeprefix("v2x-mass").strip()
        raise CliError(f"{command}: {message}" if command else message)


MAX_COUNT = 10_000_000       # episodes, workers, calls...: more is a typo, not a run


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    if v > MAX_COUNT:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_COUNT:,}, got {v:,}")
    return v


def _seconds(text: str) -> float:
    """A positive number of seconds."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return v


def _add_world_args(p: argparse.ArgumentParser, policy: str = "random") -> None:
    p.add_argument("--traffic", default="dense",
                   help="light | moderate | dense (7-11 CAVs, the paper's setting) | corridor[:N] "
                        "(N CAVs, default 100, on merge zones 1,420 m apart; pure CAV); "
                        "default dense")
    p.add_argument("--shield", default="mass", help="none | hss | mass | cs; default mass")
    p.add_argument("--policy", default=policy,
                   help="idle | random | rule | best (the best bundled for --profile: "
                        "marl-mass@PROFILE where shipped) | a controller name (marl-mass, ...: "
                        "its 1,000-episode bundled actor, seed 0) | CONTROLLER@PROFILE (its "
                        "best bundled 20,000-episode actor: marl-mass or marl-hss, provable or "
                        f"paper) | PATH.npz (a trained actor); default {policy}")
    p.add_argument("--mixed", action="store_true", help="keep HDVs (IDM) instead of all-CAV traffic")
    _add_awareness_args(p)


def _add_live_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", nargs="?", const="8765", default=None, metavar="[HOST:]PORT",
                   help="serve the run to Foxglove as it happens (WebSocket, foxglove-sdk): "
                        "open Foxglove, connect to ws://HOST:PORT; /scene (vehicles, topology "
                        "arrows), /vehicle/<id>/shield and /messages, and every message on its "
                        "key as `export` writes it; HOST defaults to 127.0.0.1, PORT to 8765; "
                        "a client must speak the WebSocket subprotocol foxglove.sdk.v1 (Foxglove "
                        "does); the first refused client is said once, later ones counted")


def _add_keys_args(p: argparse.ArgumentParser, what: str) -> None:
    """--keys DIR or --insecure, one of them required: a run's router admits only its
    identities, and an open one must be asked for."""
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--keys", default=None, metavar="DIR",
                   help=f"the run's key folder from `v2x-mass keys create`: {what}")
    g.add_argument("--insecure", action="store_true",
                   help="no authentication: an open Zenoh session (anyone on the network may "
                        "publish as anyone) and unsigned messages; for experiments")


def _add_degraded_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-degraded", action="store_true",
                   help="exit 0 even if the run was degraded (vehicles without commands, "
                        "transport faults, late commands or tick starts, rejected messages, an "
                        "agent process that died); by default such a run says what happened "
                        "and exits 3")


def _add_cluster_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="run on a Ray cluster (pip install -e \".[cluster]\"): auto (the one "
                        "`ray start` made), local (a Ray started here), HOST:PORT or "
                        f"ray://HOST:10001; {what}; results equal the local ones; default: local "
                        "processes (--workers)")


def _add_profile_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="provable",
                   help="the shields' formulation: provable (ours: braking barrier, the promise "
                        "of no collision and headway >= 0.5 s at every tick) | paper (the "
                        "paper-time HSS/MASS of the authors' code, whole: no braking barrier, "
                        "NO promise; paper:standstill-trap=off,unshielded-ticks=0 switches "
                        "those paper-time behaviours off, paper:steering=paper-time,"
                        "stepped-ahead=on makes the world step as the authors' env: "
                        "scalar path only); default provable")


def _add_awareness_args(p: argparse.ArgumentParser) -> None:
    """What a CAV can know: its sensors' range and the V2V channel (shield and policy alike);
    and which shields it runs (--profile)."""
    from v2x_mass.observation import PERCEPTION_M
    _add_profile_arg(p)
    p.add_argument("--faults", default="", metavar="SPEC",
                   help="V2V fault spec, e.g. 'drop=0.2,latency=10ms,jitter=5ms' or 'ge=0.05:0.5' "
                        "(grammar: python -c 'import v2x_mass.channel as c; help(c)')")
    p.add_argument("--sensing-range", type=float, default=PERCEPTION_M, metavar="M",
                   help=f"onboard sensor range in m (default {PERCEPTION_M:g}); 0 = V2V-only "
                        "awareness (the policy's observation and the shield both see only what "
                        "the CAV sensed or heard)")
    p.add_argument("--insider", default="", metavar="SPEC",
                   help="one or more insiders: CAVs with valid keys that lie, 'V:ATTACK[=ARG]' "
                        "joined by ';' (e.g. '3:next-speed=100', '2:announce-accel'); attacks: "
                        "const-pos, pos-offset, random-pos, const-speed, speed-offset, "
                        "random-speed, eventual-stop, data-replay, next-speed, announce-accel, "
                        "speed-cap, gparam (what each does: python -c 'import v2x_mass.insider "
                        "as i; help(i)'); simulate, run (the liar: the agent process hosting V, with its "
                        "real keys) and compare (both shields attacked alike); default none")


MAX_VEHICLES = 1000     # vehicle ids of one run (keys, agents, the world): 0 .. 999
MAX_SEEDS = 10_000      # runs of one `train --seeds`


def _span(a: int, b: int, limit: int, what: str) -> range:
    """range(a, b + 1), refused (one line) if it would hold more than `limit` values."""
    if b - a + 1 > limit:
        raise CliError(f"{what} {a}-{b} holds {b - a + 1} values (at most {limit})")
    return range(a, b + 1)


def _vehicles(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out += list(_span(int(a), int(b), MAX_VEHICLES, "--vehicles"))
            elif part.strip():
                out.append(int(part))
    except ValueError:
        raise CliError(f"bad --vehicles {text!r} (use e.g. 0,1,2 or 0-5)") from None
    if not out or min(out) < 0:
        raise CliError(f"bad --vehicles {text!r}")
    if max(out) >= MAX_VEHICLES:
        raise CliError(f"--vehicles {text!r}: vehicle ids go up to {MAX_VEHICLES - 1}")
    return sorted(set(out))


def _seed_list(text: str) -> list[int]:
    """"0,2000,2024" or "0-4" -> seeds."""
    out = []
    try:
        for part in filter(None, text.split(",")):
            lo, sep, hi = part.partition("-")
            out += (list(_span(int(lo), int(hi), MAX_SEEDS, "--seeds")) if sep and lo
                    else [int(part)])
    except ValueError:
        raise CliError(f"bad --seeds {text!r}: give e.g. 0,2000,2024 or 0-4") from None
    if not out:
        raise CliError("--seeds is empty")
    if len(out) > MAX_SEEDS:
        raise CliError(f"--seeds lists {len(out)} seeds (at most {MAX_SEEDS})")
    return out


# help for flags that many commands share, by destination; "(default X)" is added from the parser
_COMMON_HELP = {
    "episodes": "number of episodes",
    "seed": "seed of the first episode (episode i uses seed + i)",
    "json": "one JSON document on stdout instead of the table",
    "run": "run id (the world's; every key of the run starts v2x/<run>/)",
    "listen": ("Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447, or tls/HOST:PORT for "
               "mutual TLS with the run's certificates (needs --keys) (repeatable)"),
    "connect": ("Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 or tls/HOST:PORT "
                "(repeatable)"),
    "workers": "worker processes",
    "out": "output folder",
    "agents_per_process": "host K agents per process (instead of --processes)",
    "verify": "re-simulate the recording's runs and compare every V2V message bit for bit",
    "t_from": "replay from this tick of each episode",
    "t_to": "replay up to this tick of each episode",
    "shield": "none | hss | mass | cs",
    "policy": "idle | random | rule | best | a controller name | CONTROLLER@PROFILE | PATH.npz",
    "vehicles": "vehicle ids, e.g. 0,1,2 or 0-5",
}


def _document(parser: argparse.ArgumentParser) -> None:
    """Give every flag of every command a help text that states its default."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _document(sub)
            continue
        if not action.option_strings or action.help == argparse.SUPPRESS or \
                action.dest == "help":
            continue
        if action.help is None:
            action.help = _COMMON_HELP.get(action.dest, action.dest.replace("_", " "))
        d = action.default
        unset = d is None or d is False or d is argparse.SUPPRESS or d == []
        if "default" not in action.help and not unset:
            action.help += " (default: empty)" if d == "" else f" (default {d})"
        elif action.required and "required" not in action.help:
            action.help += " (required)"


def command_group(commands: dict):
    """(add_parser, main) of a module that hosts several commands, from {name: (the function
    that adds its parser to `sub`, its main)}: the registry (`tools.cli.COMMANDS`) calls them."""
    def add_parser(sub, name: str) -> None:
        commands[name][0](sub)

    def main(args) -> int:
        return commands[args.command][1](args)
    return add_parser, main
