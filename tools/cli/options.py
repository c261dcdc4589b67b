"""What the parsed arguments mean: the settings of a run, validated (one line and exit 2
when they are bad)."""

from __future__ import annotations

from v2x_mass.tools.exits import CliError
from v2x_mass.config import parse_faults, parse_insider, parse_profile


def _live(args) -> tuple[str, int] | None:
    if getattr(args, "live", None) is None:
        return None
    import socket

    from v2x_mass.tools.live import parse_live
    try:
        host, port = parse_live(args.live)
    except ValueError as e:
        raise CliError(str(e)) from None
    with socket.socket() as s:       # a busy port is one line now, not a traceback mid-run
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)    # as a server binds
        try:
            s.bind((host, port))
        except OSError as e:
            raise CliError(f"--live {host}:{port}: cannot serve there ({e.strerror or e})") \
                from None
    return host, port


def _profile(args) -> str:
    from v2x_mass.paper_shield import ProfileError
    try:
        return parse_profile(getattr(args, "profile", "provable"))
    except ProfileError as e:
        raise CliError(str(e)) from None


INSIDER_COMMANDS = ("simulate", "run", "compare", "faults")     # the commands that take --insider


def _insider(args) -> tuple:
    """The parsed --insider attacks (empty: none); one line and exit 2 when malformed."""
    from v2x_mass import insider
    text = getattr(args, "insider", "") or ""
    if text and args.command not in INSIDER_COMMANDS:
        raise CliError(f"--insider is not supported by {args.command} yet "
                       f"(only by {', '.join(INSIDER_COMMANDS)})")
    try:
        return parse_insider(text)
    except insider.InsiderError as e:
        raise CliError(str(e)) from None


def _awareness(args):
    """(FaultSpec, sensing range [m]) from --faults and --sensing-range, validated."""
    from v2x_mass import channel
    from v2x_mass.observation import PERCEPTION_M
    _insider(args)          # refused by the commands that do not take it
    try:
        faults = parse_faults(getattr(args, "faults", ""))
    except channel.FaultSpecError as e:
        raise CliError(f"bad --faults: {e}") from None
    rng = getattr(args, "sensing_range", PERCEPTION_M)
    if not rng >= 0:
        raise CliError(f"--sensing-range must be >= 0, got {rng}")
    return faults, rng


def _what(args) -> str:
    """The title of a result table: what was run."""
    return (f"shield={args.shield} policy={args.policy} traffic={args.traffic} "
            f"faults={args.faults or 'none'} sensing={args.sensing_range:g} m "
            f"profile={args.profile} "
            + (f"insider={args.insider} " if getattr(args, "insider", "") else "")
            + f"seeds={args.seed}..{args.seed + args.episodes - 1}")


def _config(args):
    from v2x_mass.simulator.runner import SHIELDS, EpisodeConfig
    from v2x_mass.simulator.scenario import ScenarioError, check_traffic

    try:
        check_traffic(args.traffic)
        if args.mixed and args.traffic.startswith("corridor"):
            raise ScenarioError("the corridor is pure CAV traffic (no --mixed)")
    except ScenarioError as e:
        raise CliError(str(e)) from None
    if args.shield not in SHIELDS:
        raise CliError(f"unknown shield {args.shield!r}; choose one of {', '.join(SHIELDS)}")
    faults, rng = _awareness(args)
    return EpisodeConfig(traffic=args.traffic, shield=args.shield, mixed=args.mixed,
                         faults=faults, sensing_range=rng, profile=_profile(args),
                         insider=_insider(args))


def _access(args):
    """The run's access rules of `--keys` (None with --insecure)."""
    if not getattr(args, "keys", None):
        return None
    from v2x_mass import access
    a = access.load_access(args.keys, args.run)
    a.router_identity()
    return a


def _check_policy(spec: str) -> None:
    from v2x_mass.policy import make_policy
    make_policy(spec)          # raises PolicyError with a clear line


def _resolve_policy(spec: str, config) -> str:
    """`spec`, checked, with "best" made the best bundled policy of the run's shield profile:
    the name a run records and its agents load."""
    from v2x_mass.policy import resolve
    spec = resolve(spec, config.profile.name)
    _check_policy(spec)
    return spec


def _check_insiders(config, seed: int, episodes: int) -> None:
    """Every --insider vehicle is a CAV of every episode to run (one line, exit 2, else)."""
    from v2x_mass.simulator.scenario import generate
    for a in config.insider:
        for s in range(seed, seed + episodes):
            if not any(sp.is_cav and sp.id == a.vehicle
                       for sp in generate(config.traffic, s, config.mixed)):
                raise CliError(f"--insider: vehicle {a.vehicle} is no CAV of the episode with "
                               f"seed {s}")
