"""One run configuration (DESIGN §10): what an episode is, parsed and validated once at the edge
(the CLI, `make_env`, a Ray job, a scenario file or recording, an EpisodeStart from the world)
and carried whole, parsed; nothing downstream parses a string of it again.

The grammars stay with their owners (the fault spec: `channel`; the shields' profile:
`paper_shield`; insider attacks: `insider`); this module is the only one that calls their
parsers (`tests/test_layering.py` checks it). A `Profile` is its text (a `str`: it prints,
compares and travels as the text) carrying its parsed name and switches.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from . import channel, insider, paper_shield
from .errors import UserError
from .observation import PERCEPTION_M


class Profile(str):
    """A profile spec ("provable", "paper", "paper:SWITCH=VALUE,..."), parsed once: `.name`
    ("provable" or "paper") and `.switches` (`paper_shield.Switches`)."""

    name: str
    switches: paper_shield.Switches

    def __new__(cls, text: str = "provable"):
        if isinstance(text, Profile):
            return text
        name, switches = paper_shield.parse_profile(text)      # ProfileError: one line
        self = super().__new__(cls, text)
        self.name, self.switches = name, switches
        return self

    def __reduce__(self):          # to worker processes parsed, not parsed again
        return _profile, (str(self), self.name, self.switches)


def _profile(text: str, name: str, switches) -> Profile:
    p = str.__new__(Profile, text)
    p.name, p.switches = name, switches
    return p


def parse_faults(text: str | None) -> channel.FaultSpec:
    """A V2V fault spec (`channel`'s grammar); raises channel.FaultSpecError."""
    return channel.parse(text)


def parse_profile(text: str) -> Profile:
    """A profile spec; raises paper_shield.ProfileError."""
    return Profile(text)


def parse_insider(text: str) -> tuple[insider.Attack, ...]:
    """Insider attacks (`insider`'s grammar; "" none); raises insider.InsiderError."""
    return insider.parse(text)


class EpisodeConfig(msgspec.Struct, frozen=True):
    """An episode's configuration, parsed; its defaults are data. Text given for `faults`,
    `profile` or `insider` is parsed here, once (the edge for Python callers); parsed values
    pass through. `encode`/`decode` carry it whole (an EpisodeStart, a recording's metadata):
    a decoded configuration is checked by its schema, its fault spec and attacks are not
    parsed again (the profile travels as its short text and is read back by `Profile`)."""

    traffic: str = "dense"
    shield: str = "mass"          # none | hss | mass | cs (`simulator.runner.SHIELDS`)
    mixed: bool = False
    faults: channel.FaultSpec = channel.FaultSpec()
    sensing_range: Annotated[float, msgspec.Meta(ge=0.0, le=1e6)] = PERCEPTION_M
    # ^ onboard sensor range [m]; 0: V2V-only awareness
    profile: Profile = Profile()  # the shields: "provable" (the promise) or "paper[:switches]"
    insider: tuple[insider.Attack, ...] = ()     # insider attacks: CAVs that lie

    def __post_init__(self):
        if isinstance(self.faults, str):
            msgspec.structs.force_setattr(self, "faults", parse_faults(self.faults))
        if not isinstance(self.profile, Profile):
            msgspec.structs.force_setattr(self, "profile", parse_profile(self.profile))
        if isinstance(self.insider, str):
            msgspec.structs.force_setattr(self, "insider", parse_insider(self.insider))
        elif isinstance(self.insider, list):
            msgspec.structs.force_setattr(self, "insider", tuple(self.insider))

    @property
    def promise_offered(self) -> bool:
        return promise_offered(self.shield, self.profile, self.sensing_range)

    @property
    def insider_text(self) -> str:
        """The insider attacks as their spec text (what people read)."""
        return insider.describe(self.insider)


def promise_offered(shield: str, profile: str, sensing_range_m: float) -> bool:
    """Whether a run offers the promise: a shield of the provable profile (hss, mass) with
    onboard sensing on. Elsewhere collisions and headways are measured, not excluded."""
    return shield in ("hss", "mass") and Profile(profile).name == "provable" \
        and sensing_range_m > 0


def _enc_hook(obj):
    if isinstance(obj, Profile):
        return str(obj)
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _dec_hook(kind, obj):
    if kind is Profile and isinstance(obj, str):
        return Profile(obj)
    raise NotImplementedError(f"cannot decode {kind!r}")


class ConfigDecodeError(UserError, ValueError):
    """An encoded configuration that does not decode (one line)."""


def to_builtins(config: EpisodeConfig) -> dict:
    """The configuration as plain data (dicts, lists, numbers, text): what EpisodeStart.config
    carries, readable as it is in a recording's export or the live view."""
    return msgspec.to_builtins(config, enc_hook=_enc_hook)


def from_builtins(data) -> EpisodeConfig:
    """`to_builtins`' inverse, checked by the schema (the fault spec and attacks arrive
    parsed); raises ConfigDecodeError, or the grammar's error for a bad profile text."""
    try:
        return msgspec.convert(data, EpisodeConfig, dec_hook=_dec_hook, strict=False)
    except msgspec.ValidationError as e:
        raise ConfigDecodeError(f"run configuration: {e}") from None


def to_json(config: EpisodeConfig) -> str:
    """The configuration as JSON text (a recording's metadata)."""
    return msgspec.json.encode(config, enc_hook=_enc_hook).decode()


def from_json(text: str) -> EpisodeConfig:
    """`to_json`'s inverse; raises ConfigDecodeError."""
    try:
        return from_builtins(msgspec.json.decode(text))
    except msgspec.DecodeError as e:
        raise ConfigDecodeError(f"run configuration: {e}") from None
