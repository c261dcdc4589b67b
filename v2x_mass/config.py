"""One run configuration (DESIGN §10): what an episode is, parsed and validated once at the edge
(the CLI, `make_env`, a Ray job, a scenario file or recording, an EpisodeStart from the world)
and carried whole, parsed; nothing downstream parses a string of it again.

The grammars stay with their owners (the fault spec: `channel`; the shields' profile:
`paper_shield`; insider attacks: `insider`); this module is the only one that calls their
parsers (`tests/test_layering.py` checks it). A `Profile` is its text (a `str`: it prints,
compares and travels as the text) carrying its parsed name and switches.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import channel, insider, paper_shield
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


@dataclass(frozen=True)
class EpisodeConfig:
    """An episode's configuration, parsed. Text given for `faults`, `profile` or `insider` is
    parsed here, once (the edge for Python callers); parsed values pass through."""

    traffic: str = "dense"
    shield: str = "mass"          # none | hss | mass | cs (`simulator.runner.SHIELDS`)
    mixed: bool = False
    faults: channel.FaultSpec = channel.FaultSpec()
    sensing_range: float = PERCEPTION_M   # onboard sensor range [m]; 0: V2V-only awareness
    profile: Profile = Profile()  # the shields: "provable" (the promise) or "paper[:switches]"
    insider: tuple = ()           # insider attacks: CAVs that lie

    def __post_init__(self):
        if isinstance(self.faults, str):
            object.__setattr__(self, "faults", parse_faults(self.faults))
        if not isinstance(self.profile, Profile):
            object.__setattr__(self, "profile", parse_profile(self.profile))
        if isinstance(self.insider, str):
            object.__setattr__(self, "insider", parse_insider(self.insider))

    @property
    def insider_text(self) -> str:
        """The insider attacks as their spec text (what EpisodeStart and recordings carry)."""
        return insider.describe(self.insider)
