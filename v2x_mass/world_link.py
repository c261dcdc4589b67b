"""The world link's intake (docs/design.md §7): one message from the other end of the world
link, taken in the same order at both ends — the world process (agents' Ready, CommandBatch,
Report) and an agent process's mailbox (SenseBatch, EpisodeStart, EpisodeEnd, Shutdown):

1. signed runs: open the envelope (cheap; a malformed one is rejected);
2. decode by the world-link schema;
3. the receiver's checks on the content (cheap: replays, a tick ahead, a sender that does not
   match its key, ...), which may reject it or drop it silently (a late command);
4. signed runs: the certificate and the signature (the costly check), then who signed it.

A rejection is counted by reason by the receiver's `reject(reason, detail)`; nothing here
raises on bad input. The receiver routes what is accepted.
"""

from __future__ import annotations

from typing import Callable

from . import messages as m
from .security import RejectedMessage

DROP = "drop"       # a content check's verdict: not a protocol error, not counted (late)

# a content check: msg -> None (accept), DROP, or the reason it is rejected
ContentCheck = Callable[[object], "str | None"]
# a signer check: (certified holder, msg) -> None, or the reason it is rejected
SignerCheck = Callable[[int, object], "str | None"]


class WorldLinkIntake:
    """Decode and check world-link messages for one receiver (`verifier`: security.Verifier,
    None for an unauthenticated run; `on_verify`: called for every signature checked)."""

    def __init__(self, verifier, reject: Callable[[str, str], None],
                 on_verify: Callable[[], None] | None = None):
        self.verifier = verifier
        self.reject = reject
        self.on_verify = on_verify

    def accept(self, key: str, payload: bytes, content: ContentCheck,
               signer: SignerCheck):
        """The decoded message, or None when it was rejected (counted) or dropped."""
        env = None
        if self.verifier is not None:
            try:
                env = self.verifier.envelope(payload)
            except RejectedMessage as e:
                return self.reject(e.reason, key)
            payload = env.payload
        try:
            msg = m.decode_world(payload)
        except m.MessageError as e:
            return self.reject(e.reason, key)
        verdict = content(msg)
        if verdict == DROP:
            return None
        if verdict is not None:
            return self.reject(verdict, key)
        if env is not None:
            if self.on_verify is not None:
                self.on_verify()
            try:
                holder = self.verifier.check(env)
            except RejectedMessage as e:
                return self.reject(e.reason, key)
            verdict = signer(holder, msg)
            if verdict is not None:
                return self.reject(verdict, key)
        return msg
