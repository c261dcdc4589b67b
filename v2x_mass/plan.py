"""What one tick of a vehicle core plans and reports: `Plan` (the outcome of `prepare`, consumed
by `resolve`) and `Diagnostics` (the shield's per-tick diagnostics), shared by the core and its
shield formulations (`formulation`)."""

from __future__ import annotations

from dataclasses import dataclass, field

OBSTACLE_ID = -1             # the obstacle at the merge lane's end
VIRTUAL_ID = -3              # the stopped virtual front at the perception edge


@dataclass(slots=True)
class Plan:
    """The outcome of `prepare`, consumed by `resolve`."""

    accel: float
    steering: float
    g: float
    fronts: list                      # [(Observed, role, optional, standstill_gap)]
    parents: tuple[int, ...]
    lane_change: str | None = None    # None, "ok" or the abort reason


@dataclass
class Diagnostics:
    """Per-tick shield diagnostics of one CAV."""

    slack: float = 0.0
    feasible: bool = True
    active: list = field(default_factory=list)
    cooperative: dict = field(default_factory=dict)
    fallback: str | None = None
    lane_change: str | None = None
    yields: tuple = ()                  # ids of the fronts yielded to (MASS, optional rows)

    def counts(self) -> dict[str, int]:
        """This tick's shield counters: yield rows present and binding, cooperative and
        worst-case fronts, lane-change permissions by outcome, fallbacks by reason."""
        out = {}
        if self.yields:
            out["yield_rows"] = len(self.yields)
            out["yield_binding"] = len({i for i, _ in self.active if i in self.yields})
        coop = sum(1 for v in self.cooperative.values() if v)
        if self.cooperative:
            out["cooperative_fronts"] = coop
            out["worst_case_fronts"] = len(self.cooperative) - coop
        if self.lane_change is not None:
            out[f"lane_change:{self.lane_change}"] = 1
        if self.fallback is not None:
            out[f"fallback:{self.fallback}"] = 1
        return out
