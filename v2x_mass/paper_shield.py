"""The paper profile: the paper-time HSS and MASS of the authors' code, whole (`--profile paper`).

A port of the formulation the paper's Table was produced with (authors' code near commit
77c365c, ../shared/reference/reference-marl-mass.md §3), not of our provable shield. It does NOT
carry the promise: there is no braking barrier, a leader is assumed to brake for one tick only,
and the barrier may be violated and recovered from gradually (eta > 0).

Per CAV and tick (`select`, `constrain_adjacent`, `solve`):

* **Slots** (`select`): of the 5 known vehicles nearest by |lane distance| (Euclidean distance
  < 180 m), the first adjacent-lane vehicle behind is the adjacent rear `oar`, the first
  adjacent-lane vehicle ahead (or level) the adjacent leader `oa`, the first own-lane (or
  next-lane) vehicle strictly ahead the leader `ol`; a vehicle steering into the ego's lane within
  3.5 m (|heading| > 0.037 rad towards it) counts as a leader, not as adjacent. Then the
  obstacle (any distance ahead): |dy| <= 2 m makes it the leader if nearer, 2 < |dy| <= 4 m the
  adjacent leader. Empty slots are stopped virtual vehicles 181 m ahead (behind for `oar`).
* **Barriers** h = x_front - x_rear - L - d, d = tau vx_e + L + buffer (tau vx_oar' for the rear,
  vx_oar' = max(vx_oar + a_max dt, 1)), buffer = (a_max + 0.1) dt tau, vx_e >= 1 m/s; MASS adds
  ADJ_BUFFER_M to h_lona while `constrain_adj`.
* **QP** on the ego's next x-speed u = v_ll + dv (v_ll = vx_e + a_nom dt), slack eps with weight
  1e18 (solved in its limit, `shield.solve_closed_form`): h_lon(x+) >= (1 - eta) h_lon(x) - eps,
  and in MASS also h_lona when `constrain_adj`; hard bounds [v - 12.5 dt, v + 6 dt] (MASS:
  >= 0) on u. x+ moves the ego by g_e u dt (g_e from its previous tick); HSS moves the leaders by
  their worst-case displacement vx dt - 12.5 dt^2 / 2 (the rear by vx dt + 6 dt^2 / 2), MASS by
  g_o max(0, vx_o + a_o dt) dt with the parent's applied safe acceleration a_o and g-parameter
  g_o of this tick (a vehicle without them: a_o = -12.5, g_o = 1, the reference's HDV rule; the
  obstacle: 0, 0; the rear: +6 m/s^2, g 1).
* **Permission**, every shielded tick, at the ego's safe input: h_lona(x) >= 0, its one-step
  invariance, h_lonr(x) >= 0 and its invariance; otherwise the lane change is aborted at any
  time (the CAV steers back to its current lane). h_lona's invariance holds within
  `PERMISSION_TOL_M`: where MASS's adjacent row binds, the reference's interior-point solution
  lies just inside it and the permission holds, while the closed form lands on the row.
* **Parity** with the authors' code is checked call by call on shield calls recorded in their
  env (`tools/reference_env`, `tests/data/reference-paper-calls.jsonl`).
* **Hysteresis** (MASS): `collaborate_adj` = the invariance of h_lona at the safe input (tolerance
  1e-6), used at the next tick: `constrain_adj` = collaborate_adj and (the adjacent leader's
  requested lane is the ego's lane, or the ego's requested lane is the adjacent leader's).
* **Switches** (`Switches`, paper-time defaults; in a profile string as
  `paper:standstill-trap=off,unshielded-ticks=0`): `standstill_trap` (the nominal input and
  MASS's derived acceleration use vx clamped at 1 m/s, so a MASS CAV below 0.6 m/s cannot
  restart) and `unshielded_ticks` (the first two ticks of an episode are not shielded).
  Two more make the world behave as the authors' env (found on their own scenes,
  `tools/reference_env/on_their_scenes.py --trace`; off by default, as the 20,000-episode runs
  were trained): `steering=paper-time` (their lane keeping returns the commanded slip angle
  as the steering angle, `control.steering_control`; ours by default highway-env 1.12's
  atan(2 tan beta)) and `stepped-ahead=on` (their env steps its vehicles front to back, so a
  CAV's slot tests see the vehicles ahead of it already moved: `stepped`, `select`). With both
  on, our episodes from their scenes follow theirs to ~1e-3 m (docs/results/paper-profile.md).

Kept from the paper-time code on purpose: the cosine applied twice in MASS (vx_o then g_o), HSS's
acceleration derived from the speed while the QP is in x-speeds, the obstacle treated as a 5 m
vehicle, the 181 m virtual vehicles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Iterable

import msgspec

from . import roadmap
from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S, LENGTH_M
from .messages import Observed
from .shield import Row, solve_closed_form
from .errors import UserError

PROFILES = ("provable", "paper")
TAU_S = 0.5
ETA = 0.0325                        # paper-time configs (later 0.03125)
BUFFER_M = (A_MAX_MPS2 + 0.1) * DT_S * TAU_S     # 0.2033 m
ADJ_BUFFER_M = 2.0134               # the reference's, underived
VIRTUAL_OFFSET_M = 181.0            # perception 180 m + 1 m
PERCEPTION_M = 180.0
NEAREST = 5                         # close_vehicles_to(count=5)
APPROACH_DY_M = 3.5
APPROACH_HEADING_RAD = 0.037
OBSTACLE_LEAD_DY_M = 2.0
OBSTACLE_ADJ_DY_M = 4.0
COLLABORATE_TOL = 1e-6
# The reference solves the QP with cvxopt's interior-point method, which stops 1e-10..1e-8 m
# inside a binding row; its permission then holds (>= 0, no tolerance). The closed form lands on
# the row, +-2e-15 m, so the permission accepts that row's own boundary within this tolerance [m].
PERMISSION_TOL_M = 1e-9
UNSHIELDED_TICKS = 2                # the reference shields from its third history entry
MIN_VX_MPS = 1.0
MIN_COEF = 1e-3 * DT_S
OBSTACLE_ID = -1


@dataclass(frozen=True, slots=True)
class Switches:
    """The paper-time behaviours that can be switched off, and two of the authors' env that
    can be switched on (module docstring)."""

    standstill_trap: bool = True
    unshielded_ticks: int = UNSHIELDED_TICKS
    paper_steering: bool = False     # steering=paper-time: the steering angle is the slip command
    stepped_ahead: bool = False      # stepped-ahead=on: slot tests see vehicles ahead stepped


class ProfileError(UserError, ValueError):
    """A profile string that does not parse."""


def parse_profile(text: str) -> tuple[str, Switches]:
    """(name, switches) of "provable", "paper" or "paper:SWITCH=VALUE,..."."""
    name, _, rest = text.partition(":")
    if name not in PROFILES:
        raise ProfileError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    if rest and name != "paper":
        raise ProfileError(f"only the paper profile takes switches, got {text!r}")
    sw = Switches()
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if key == "standstill-trap" and value in ("on", "off"):
            sw = replace(sw, standstill_trap=value == "on")
        elif key == "unshielded-ticks" and value.isdigit():
            sw = replace(sw, unshielded_ticks=int(value))
        elif key == "steering" and value in ("paper-time", "1.12"):
            sw = replace(sw, paper_steering=value == "paper-time")
        elif key == "stepped-ahead" and value in ("on", "off"):
            sw = replace(sw, stepped_ahead=value == "on")
        else:
            raise ProfileError(f"bad paper switch {item!r}; the switches are "
                               "standstill-trap=on|off, unshielded-ticks=N, "
                               "steering=paper-time|1.12 and stepped-ahead=on|off")
    return name, sw


def same_lane(lane: int, other: int) -> bool:
    """Reference `is_same_lane`: `other` is `lane` or `lane`'s next lane."""
    return other == lane or other == roadmap.next_lane(lane)


def adjacent(lane_a: int, lane_b: int) -> bool:
    """Reference `is_adj_lane` in either direction (lanes of one road one id apart, also through
    a lane's next lane)."""
    return lane_b in roadmap.ADJACENT[lane_a] or lane_a in roadmap.ADJACENT[lane_b]


def requested_lane(lane: int, hl_action: int, x: float, y: float) -> int:
    """Reference `get_target_lane`: the lane a meta-action requests, if reachable (else own)."""
    from .control import LANE_LEFT, LANE_RIGHT
    if hl_action not in (LANE_LEFT, LANE_RIGHT):
        return lane
    cand = roadmap.side_lane(lane, -1 if hl_action == LANE_LEFT else +1)
    if cand is not None and roadmap.is_reachable_from(cand, x, y):
        return cand
    return lane


def approaching(ego: Observed, o: Observed) -> bool:
    """Reference `is_approaching_same_lane`: o level or ahead, within 3.5 m laterally and heading
    towards the ego's side."""
    if o.x - ego.x < 0.0:
        return False
    dy = o.y - ego.y
    if abs(dy) > APPROACH_DY_M:
        return False
    return o.heading > APPROACH_HEADING_RAD if dy < 0.0 else o.heading < -APPROACH_HEADING_RAD


@dataclass(frozen=True, slots=True)
class Slots:
    """The vehicles of one CAV's paper-time CBF (None: a virtual vehicle)."""

    leader: Observed | None = None           # ol
    adjacent: Observed | None = None         # oa
    adjacent_rear: Observed | None = None    # oar


def stepped(o: Observed) -> Observed:
    """`o` one tick on, as the authors' env shows it to the vehicles behind it (that env steps
    its vehicles front to back, so a vehicle ahead has moved when a CAV's shield runs): its
    position moved at its speed along its course in effect, its lane there; the rest as is."""
    x = o.x + o.speed * math.cos(o.course) * DT_S
    y = o.y + o.speed * math.sin(o.course) * DT_S
    return msgspec.structs.replace(o, x=x, y=y, lane=roadmap.closest_lane(x, y))


def select(own: Observed, known: Iterable[Observed], stepped_ahead: bool = False) -> Slots:
    """Reference `multi_agent_state`: the slots from what the CAV knows (see the docstring).
    `stepped_ahead` (the `stepped-ahead=on` switch): the tests (distance, order, lanes, ahead
    or behind, approaching) see every vehicle ahead of the ego at `stepped(o)`, as the
    authors' env does; the slots keep what the CAV knows of it (their env's `state_hist[-2]`)."""
    near = []
    for o in known:
        if o.id < 0 or o.id == own.id:
            continue
        p = stepped(o) if stepped_ahead and o.x > own.x else o
        if (p.x - own.x) ** 2 + (p.y - own.y) ** 2 < PERCEPTION_M ** 2:
            near.append((p, o))
    near.sort(key=lambda po: abs(po[0].x - own.x))
    ol = oa = oar = None
    for p, o in near[:NEAREST]:
        d = p.x - own.x
        app = approaching(own, p)
        if not app and adjacent(own.lane, p.lane):
            if oar is None and d < 0.0:
                oar = o
            elif oa is None and d >= 0.0:
                oa = o
        elif ol is None and (same_lane(own.lane, p.lane) or app) and d > 0.0:
            ol = o
    for o in known:
        if o.id != OBSTACLE_ID or own.x > o.x:
            continue
        dy = abs(o.y - own.y)
        if (ol is None or o.x <= ol.x) and dy <= OBSTACLE_LEAD_DY_M:
            ol = o
        if (oa is None or o.x <= oa.x) and OBSTACLE_LEAD_DY_M < dy <= OBSTACLE_ADJ_DY_M:
            oa = o
    return Slots(ol, oa, oar)


def constrain_adjacent(collaborate_adj: bool, own: Observed, own_hl: int, oa: Observed | None,
                       oa_hl: int | None) -> bool:
    """Whether MASS keeps the adjacent leader's row this tick (`oa_hl`: its last announced
    meta-action, None if unknown): the previous tick's h_lona was invariant, and the adjacent
    leader requests the ego's lane or the ego requests the adjacent leader's."""
    if not collaborate_adj or oa is None or oa.id < 0 or oa_hl is None:
        return False
    return (same_lane(own.lane, requested_lane(oa.lane, oa_hl, oa.x, oa.y))
            or same_lane(oa.lane, requested_lane(own.lane, own_hl, own.x, own.y)))


@dataclass(frozen=True, slots=True)
class Other:
    """One slot's vehicle as the QP reads it."""

    x: float
    vx: float                 # x-speed at the start of the tick: speed cos(heading) [m/s]
    accel: float = A_MIN_MPS2  # MASS: its applied safe acceleration this tick [m/s^2]
    g: float = 1.0            # MASS: its g(x_o) = cos(psi + beta) after its step
    virtual: bool = False


def virtual(x: float) -> Other:
    return Other(x, 0.0, 0.0, 0.0, True)


@dataclass(frozen=True, slots=True)
class Scene:
    """One CAV's paper-time shield call: plain numbers."""

    mode: str                 # "hss" | "mass"
    x: float
    speed: float
    vx: float                 # speed cos(heading)
    g: float                  # the ego's g from its previous tick
    nominal_accel: float
    leader: Other
    adjacent: Other
    adjacent_rear: Other
    constrain_adj: bool = False
    standstill_trap: bool = True
    eta: float = ETA


@dataclass
class PaperResult:
    accel: float              # applied [m/s^2]
    next_vx: float            # the QP's safe x-speed u [m/s]
    slack: float
    lane_change_ok: bool
    reason: str               # "ok", "adjacent-front" or "adjacent-rear"
    collaborate_adj: bool     # MASS hysteresis for the next tick
    h: dict = field(default_factory=dict)        # barrier values at x [m]
    active: list = field(default_factory=list)   # binding rows: "lon", "lona", "bound"


def _displacement(o: Other, mode: str, rear: bool) -> float:
    """How far the QP moves a slot's vehicle this tick [m]."""
    if o.virtual:
        return 0.0
    if mode == "hss":
        a = A_MAX_MPS2 if rear else A_MIN_MPS2
        return o.vx * DT_S + 0.5 * a * DT_S * DT_S
    if rear:
        return max(0.0, o.vx + A_MAX_MPS2 * DT_S) * DT_S
    return o.g * max(0.0, o.vx + o.accel * DT_S) * DT_S


@dataclass(frozen=True, slots=True)
class Problem:
    """One call's QP in the reference's terms: rows `coef dv - eps <= rhs` (the reference's
    G u <= h: rhs of the CBF rows are its h[0] and h[3]), bounds lo <= dv <= hi (its h[1] = hi,
    h[2] = -lo), the barriers at x and the slots' displacements this tick [m]."""

    rows: list
    lo: float
    hi: float
    v_ll: float               # the nominal next x-speed [m/s]
    vx_clamped: float
    h: dict
    moves: dict


def problem(s: Scene) -> Problem:
    """Barriers, rows and bounds of one call (module docstring)."""
    vxc = max(s.vx, MIN_VX_MPS)
    base = vxc if s.standstill_trap else s.vx
    v_ll = base + s.nominal_accel * DT_S
    v_min = s.speed + A_MIN_MPS2 * DT_S
    if s.mode == "mass":
        v_min = max(0.0, v_min)
    v_max = s.speed + A_MAX_MPS2 * DT_S
    d = TAU_S * vxc + LENGTH_M + BUFFER_M
    rear_v = s.adjacent_rear.vx + A_MAX_MPS2 * DT_S
    d_rear = TAU_S * max(rear_v, MIN_VX_MPS) + LENGTH_M + BUFFER_M
    constrain = s.mode == "mass" and s.constrain_adj
    q_lon = -LENGTH_M - d
    q_lona = -LENGTH_M - d - (ADJ_BUFFER_M if constrain else 0.0)
    q_lonr = -LENGTH_M - d_rear
    h_lon = s.leader.x - s.x + q_lon
    h_lona = s.adjacent.x - s.x + q_lona
    h_lonr = s.x - s.adjacent_rear.x + q_lonr
    d_ol = _displacement(s.leader, s.mode, False)
    d_oa = _displacement(s.adjacent, s.mode, False)
    d_oar = _displacement(s.adjacent_rear, s.mode, True)
    coef = max(s.g * DT_S, MIN_COEF)
    eta = s.eta
    rows = [Row(coef, eta * h_lon + d_ol - s.g * DT_S * v_ll, 0, "lon", False)]
    if constrain:
        rows.append(Row(coef, eta * h_lona + d_oa - s.g * DT_S * v_ll, 1, "lona", False))
    return Problem(rows, v_min - v_ll, v_max - v_ll, v_ll, vxc,
                   {"lon": h_lon, "lona": h_lona, "lonr": h_lonr},
                   {"lon": d_ol, "lona": d_oa, "lonr": d_oar})


def solve(s: Scene) -> PaperResult:
    """The paper-time shield for one CAV and tick (module docstring)."""
    pr = problem(s)
    rows, lo, hi, v_ll, eta = pr.rows, pr.lo, pr.hi, pr.v_ll, s.eta
    h_lona, h_lonr = pr.h["lona"], pr.h["lonr"]
    dv, eps = solve_closed_form(rows, lo, hi)
    dv = min(max(dv, lo), hi)
    u = v_ll + dv
    active = [r.kind for r in rows if r.coef * dv - eps >= r.rhs - 1e-9]
    if dv in (lo, hi):
        active.append("bound")
    ego_move = s.g * u * DT_S
    # one-step invariance margins h(x+) - (1 - eta) h(x) [m]; only h_lona can be a QP row
    lona_margin = h_lona + pr.moves["lona"] - ego_move + (eta - 1.0) * h_lona
    lonr_margin = h_lonr + ego_move - pr.moves["lonr"] + (eta - 1.0) * h_lonr
    reason = "ok"
    if not (h_lona >= 0.0 and lona_margin >= -PERMISSION_TOL_M):
        reason = "adjacent-front"
    elif not (h_lonr >= 0.0 and lonr_margin >= 0.0):
        reason = "adjacent-rear"
    collaborate = s.mode == "mass" and lona_margin >= -COLLABORATE_TOL
    # what the applied acceleration is taken of (paper-time HSS: the speed)
    ref = s.speed if s.mode == "hss" else (pr.vx_clamped if s.standstill_trap else s.vx)
    return PaperResult(accel=(u - ref) / DT_S, next_vx=u, slack=eps,
                       lane_change_ok=reason == "ok", reason=reason, collaborate_adj=collaborate,
                       h=pr.h, active=active)
