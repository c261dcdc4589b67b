"""`v2x-mass record`, `replay`, `inspect`, `export`, `diff`: MCAP recordings of runs."""

from __future__ import annotations

import argparse
import json

from v2x_mass.tools.cli.common import _add_keys_args, command_group
from v2x_mass.tools.exits import CliError, run_async


def _rate(text: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (r == 0.0 or 1e-3 <= r <= 1e3):
        raise argparse.ArgumentTypeError(f"{text!r}: give 0 (as fast as possible) or a rate "
                                         "from 0.001 to 1000")
    return r


def _add_record(sub) -> None:
    rc = sub.add_parser("record", help="record a run's messages to MCAP (a Zenoh subscriber)",
                        description="Subscribe to v2x/<run>/** and write MCAP until the world "
                                    "shuts down or SIGINT.")
    rc.add_argument("--run", required=True)
    rc.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    _add_keys_args(rc, "the recorder logs in as the run's read-only identity "
                       "(identity-recorder.json)")
    rc.add_argument("file", help="the MCAP file to write")


def _add_replay(sub) -> None:
    rp = sub.add_parser("replay", help="re-publish a recording, or verify it bit for bit",
                        description="Re-publish a recording onto Zenoh (exact bytes), or with "
                                    "--verify re-simulate it from its recorded settings and "
                                    "compare every V2V message bit for bit.")
    rp.add_argument("file", help="an MCAP recording (`record` or `run --record`)")
    rp.add_argument("--verify", action="store_true")
    rp.add_argument("--rate", type=_rate, default=1.0,
                    help="1 = recorded pace, 0 = as fast as possible, else 0.001 to 1000 "
                         "(default 1)")
    rp.add_argument("--from", dest="t_from", type=int, default=None, metavar="TICK")
    rp.add_argument("--to", dest="t_to", type=int, default=None, metavar="TICK")
    rp.add_argument("--only", default=None, help="a message kind (state, ...) or a vehicle id")
    rp.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    rp.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    rp.add_argument("--json", action="store_true")


def _add_inspect(sub) -> None:
    ip = sub.add_parser("inspect", help="summarise a recording: counts, drops, events")
    ip.add_argument("file", help="an MCAP recording")
    ip.add_argument("--json", action="store_true")


def _add_export(sub) -> None:
    ex = sub.add_parser("export", help="a JSON-encoded copy of a recording (for Foxglove)")
    ex.add_argument("file", help="an MCAP recording (msgpack messages)")
    ex.add_argument("out", help="the JSON-encoded MCAP copy to write")


def _add_diff(sub) -> None:
    df = sub.add_parser("diff", help="the first divergent message of two recordings")
    df.add_argument("a", help="the first MCAP recording")
    df.add_argument("b", help="the second MCAP recording (exit 1 if they differ)")
    df.add_argument("--json", action="store_true")


def cmd_record(args) -> int:
    from v2x_mass.tools import run as rt
    identity = None
    if args.keys:
        from v2x_mass import access
        identity = access.load_identity(args.keys, access.RECORDER)
    n = run_async(rt.record_main(args.run, args.connect, args.file, identity))
    print(f"recorded {n} messages to {args.file}")
    return 0


def cmd_replay(args) -> int:
    from v2x_mass.tools import record
    from v2x_mass.tools import run as rt

    if args.verify:
        result = record.verify(args.file)
        if args.json:
            print(json.dumps(result))
        else:
            first = result["first_mismatch"]
            print(("identical" if result["identical"] else "DIFFERENT") +
                  f": {result['messages']} recorded V2V messages, {result['resimulated']} "
                  f"re-simulated" + ("" if first is None else
                                     f"; first mismatch: {_message_at(first)}"))
        return 0 if result["identical"] else 1
    if not args.listen and not args.connect:
        raise CliError("replay needs --listen ENDPOINT or --connect ENDPOINT (or --verify)")
    _, records = record.read_whole(args.file, "replay it")
    n = run_async(rt.replay_main(records, args.listen, args.connect, args.rate, args.t_from,
                                 args.t_to, args.only))
    print(json.dumps({"published": n, "complete": True}) if args.json else f"published {n} messages")
    return 0


def cmd_inspect(args) -> int:
    from v2x_mass.tools import record
    doc = record.inspect(args.file)
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{doc['file']}: {doc['messages']} messages over {doc['log_span_s']:.1f} s of virtual "
          f"time{'' if doc['complete'] else ' (INCOMPLETE: read up to the first bad chunk)'}")
    if doc["problem"]:
        print(f"problem:     {doc['problem']}")
    print("per kind:    " + ", ".join(f"{k} {v}" for k, v in sorted(doc["per_kind"].items())))
    print("per vehicle: " + ", ".join(f"{k} {v}" for k, v in sorted(doc["per_vehicle"].items(),
                                                                   key=lambda kv: int(kv[0]))))
    print("channel:     " + (", ".join(f"{k} {v}" for k, v in doc["channel"].items())
                             or "no V2V message"))
    ev = doc["events"]
    print(f"events:      fallbacks {ev['fallback_count']}, slack active {ev['slack_count']}, "
          f"headway below 0.5 s {ev['headway_below_tau_count']}, "
          f"undecodable messages {ev['undecodable_messages']}")
    return 0


def cmd_diff(args) -> int:
    from v2x_mass.tools import record
    doc = record.diff(args.a, args.b)
    first = doc["first_divergence"]
    print(json.dumps(doc) if args.json else
          ("identical" if first is None else f"first divergent message: {_message_at(first)}") +
          f"; mean State speed delta {doc['mean_state_speed_delta_mps']:+.3f} m/s")
    return 0 if first is None else 1


def _message_at(d: dict) -> str:
    """Where two message sets first differ (`record.first_divergence`), in words."""
    sides = [k for k in d if k not in ("episode", "key", "tick", "seq")]
    there = [s[3:] if s.startswith("in_") else s for s in sides if d[s]]
    how = ("in both, different bytes" if len(there) == 2 else
           f"only in {there[0]}" if there else "in neither")
    return f"episode {d['episode']}, {d['key']}, tick {d['tick']}, seq {d['seq']} ({how})"


def cmd_export(args) -> int:
    from v2x_mass.tools import record
    n = record.export_json(args.file, args.out)
    print(f"wrote {n} JSON messages to {args.out}")
    return 0


# command -> (its parser, its main)
add_parser, main = command_group({
    "record": (_add_record, cmd_record),
    "replay": (_add_replay, cmd_replay),
    "inspect": (_add_inspect, cmd_inspect),
    "export": (_add_export, cmd_export),
    "diff": (_add_diff, cmd_diff),
})
