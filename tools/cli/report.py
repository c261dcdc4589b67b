"""What the commands print: progress, the table of episodes, a distributed run's figures and
problems, and whether it was degraded (its exit code)."""

from __future__ import annotations

import json
import os
import sys

from v2x_mass.tools.exits import EXIT_DEGRADED
from v2x_mass.tools.run import RUNTIME_COUNTERS, degradations  # noqa: F401  (the CLI's report)


STARTED_AFTER_S = 2.0   # work of few steps says it started when its first step takes this long


class _PlainProgress:
    """Progress for a stderr that is not a terminal: a plain line at every tenth of the work
    (work of fewer than 10 steps: a line at every step, and one saying it started when the
    first step takes more than STARTED_AFTER_S; an error before then stays the only line),
    with rich's add_task/advance/update calls."""

    def __init__(self, label: str):
        self.label, self.total, self.done, self.shown = label, 0, 0, 0
        self._started = None          # the timer of the "started" line

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._quiet()
        return False

    def add_task(self, _description, total: int = 0):
        self.total = total or 0
        if 0 < self.total < 10 and self._started is None:
            import threading
            self._started = threading.Timer(STARTED_AFTER_S, lambda: print(
                f"{self.label}: {self.done}/{self.total} (started)", file=sys.stderr,
                flush=True))
            self._started.daemon = True
            self._started.start()
        return 0

    def _quiet(self):
        if self._started is not None:
            self._started.cancel()

    def update(self, _task, completed: int | None = None, total: int | None = None, **_):
        if total is not None:
            self.total = total
        if completed is not None:
            self.done = completed
        self._say()

    def advance(self, _task, n: int = 1):
        self.done += n
        self._say()

    def _say(self):
        if self.total <= 0:
            return
        if self.total < 10:                 # few steps: every one
            if self.done > self.shown:
                self._quiet()
                self.shown = self.done
                print(f"{self.label}: {self.done}/{self.total} "
                      f"({self.done * 100 // self.total} %)", file=sys.stderr, flush=True)
            return
        tenth = min(10, self.done * 10 // self.total)
        if tenth > self.shown:
            self.shown = tenth
            print(f"{self.label}: {self.done}/{self.total} ({tenth * 10} %)", file=sys.stderr,
                  flush=True)


def _progress(total: int, label: str, enabled: bool, unit: str = ""):
    """A rich progress bar on a terminal; plain lines every 10 % otherwise (`enabled` False:
    nothing at all)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.console import Console

    if enabled and not sys.stderr.isatty():
        return _PlainProgress(f"{label} {unit}".strip())
    return Progress(TextColumn(label), BarColumn(),
                    TextColumn("{task.completed}/{task.total} " + unit), TimeRemainingColumn(),
                    console=Console(stderr=True), disable=not enabled, transient=True)


def _print_table(doc: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for col in ("seed", "CAVs", "ramp", "collisions", "min headway s", "min headway/tick s",
                "min barrier m", "speed m/s", "merge %", "ticks"):
        t.add_column(col, justify="right")

    def barrier(v):
        return "-" if v is None else f"{v:.2f}"
    for e in doc["episodes"]:
        t.add_row(str(e["seed"]), str(e["n_cavs"]), str(e["n_ramp_cavs"]), str(e["collisions"]),
                  f"{e['min_headway_s']:.3f}", f"{e['min_headway_tick_s']:.3f}",
                  barrier(e["min_barrier_m"]), f"{e['mean_speed_mps']:.2f}",
                  f"{e['merge_percent']:.1f}", str(e["ticks"]))
    s = doc["summary"]
    t.add_row("all", "", "", str(s["collisions"]), f"{s['min_headway_s']:.3f}",
              f"{s['min_headway_tick_s']:.3f}", barrier(s["min_barrier_m"]),
              f"{s['mean_speed_mps']:.2f}", f"{s['merge_percent']:.1f}", "", style="bold")
    # piped: wide enough that no header is cut (rich assumes 80 columns off a terminal)
    Console(width=None if sys.stdout.isatty() else 160).print(t)
    print("legend: ramp = CAVs that started on the ramp; merge % = of those, the share that "
          "left the ramp lanes; min headway s = at decisions (the paper's metric), /tick = at "
          "every tick (the promise); min barrier m = smallest braking-barrier margin on ground "
          "truth (< 0: broken); all = minima, sums and means over the episodes")
    if s.get("episodes") and doc.get("profile", "provable").startswith("paper"):
        print("promise: not offered (the paper profile's shields have no braking barrier; "
              "collisions and headways below 0.5 s are measured, not excluded)")
    elif s.get("episodes") and doc.get("promise_offered") is False:
        print("promise: not offered (no provable shield with sensing on: shield none or cs, "
              "or V2V-only awareness; collisions and headways are measured, not excluded)")
    elif s.get("episodes"):
        kept = s["collisions"] == 0 and s["min_headway_tick_s"] >= 0.5
        print(f"promise kept (0 collisions, headway >= 0.5 s at every tick): "
              f"{'yes' if kept else 'NO'}")
        print("invariants: braking barrier broken on "
              f"{s['barrier_violations']} (tick, CAV, front) pairs, gap below tau v + d0 on "
              f"{s['gap_violations']}, announced speed not applied "
              + ("- (no CAV announced a speed)" if s["announce_mismatches"] is None
                 else f"{s['announce_mismatches']} times"))
    if s.get("misbehaviour_reports"):
        print(f"misbehaviour reports: {s['misbehaviour_reports']} ("
              + ", ".join(f"{k} {n}" for k, n in s["misbehaviour_by_reason"].items()) + ")")


def _exit_code(rt: dict, args) -> int:
    """0, or EXIT_DEGRADED (said on stderr) unless --allow-degraded."""
    problems = rt["degraded"]
    if not problems:
        return 0
    print(f"v2x-mass: degraded run: {'; '.join(problems)}"
          + ("" if args.allow_degraded else " (exit 3; --allow-degraded accepts it)"),
          file=sys.stderr)
    return 0 if args.allow_degraded else EXIT_DEGRADED


def runtime_problems(rt: dict) -> str:
    """One line: what a distributed run had to work around, in words (or that nothing was)."""
    parts = []
    fb = rt.get("fallbacks", {})
    labels = {"infeasible:barrier": "the barrier", "infeasible:cbf": "only the paper CBF rows"}
    if fb:
        parts.append("strongest braking because no input met every row: " + ", ".join(
            f"{n} ticks ({labels.get(k, k)})" for k, n in sorted(fb.items())))
    parts += [f"{rt[key]} {what}" for key, (_, what) in RUNTIME_COUNTERS.items() if rt.get(key)]
    if rt.get("rejected"):
        parts.append("rejected messages " + ", ".join(f"{k} {n}" for k, n in
                                                      sorted(rt["rejected"].items())))
    return "run problems: " + ("; ".join(parts) if parts else "none")


def _emit(doc: dict, args, title: str) -> None:
    if args.json:
        print(json.dumps(doc))
        return
    _print_table(doc, title)
    rt = doc.get("runtime")
    if rt:
        print(f"tick resolution latency: p50 {rt['tick_latency_p50_ms']:.2f} ms, "
              f"p99 {rt['tick_latency_p99_ms']:.2f} ms (commands in at the world: p99 "
              f"{rt['command_latency_p99_ms']:.2f} ms); security {rt.get('security', 'off')}, "
              f"access {rt.get('access', 'off')}")
        cpu = rt["cpu"]
        print(f"CPU per tick: agents {cpu['agents_ms_per_tick']:.1f} ms, world and its "
              f"router {cpu['world_ms_per_tick']:.1f} ms; {cpu['cores_busy']:.2f} of "
              f"{os.cpu_count()} cores busy over the ticks; per vehicle-tick "
              f"{cpu['agents_ms_per_vehicle_tick']:.2f} ms of agent CPU, "
              f"{rt['v2v_load']['received_per_vehicle_tick']:.1f} samples received, "
              f"{rt['v2v_load']['verified_per_vehicle_tick']:.1f} signatures checked")
        print(runtime_problems(rt))


def in_words(value) -> str:
    """A value of a --json document as a person reads it: numbers to 4 significant digits (whole
    numbers from 10,000),
    yes/no, "-" for none, mappings as "key value, ...", long lists cut after 8 items."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.0f}" if 1e4 <= abs(value) < 1e15 else f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(f"{k} ({in_words(v)})" if isinstance(v, (dict, list)) and v
                         else f"{k} {in_words(v)}" for k, v in value.items()) or "none"
    if isinstance(value, (list, tuple)):
        shown = ", ".join(in_words(v) for v in value[:8])
        return shown + (f", ... ({len(value)} in all)" if len(value) > 8 else "") or "none"
    return str(value)


def print_fields(doc: dict, width: int = 28) -> None:
    """A --json document's fields one per line (a nested mapping: its fields indented)."""
    for k, v in doc.items():
        if isinstance(v, dict) and v and any(isinstance(x, (dict, list)) for x in v.values()):
            print(f"{k:>{width}}:")
            for k2, v2 in v.items():
                print(f"{'':>{width}}  {k2}: {in_words(v2)}")
        else:
            print(f"{k:>{width}}: {in_words(v)}")
