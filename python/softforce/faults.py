"""Who may clear a fault (``docs/safety.md``, "Authority"), from the one table in sfa_core."""

from __future__ import annotations

from . import _core

#: Every fault's authority: "person" or "procedure" (on a simulated plant; on real pumps every
#: fault is a person's).
AUTHORITY: dict[str, str] = {name: who for name, who, _limit in _core.FAULT_AUTHORITY}
#: The limit faults: the only person's faults ``allow_faults`` steps past, on a simulated plant.
LIMIT_FAULTS: frozenset[str] = frozenset(name for name, _, limit in _core.FAULT_AUTHORITY if limit)


def may_step_past(fault: str, *, simulated: bool, allow_faults: bool) -> bool:
    """True when library code may clear ``fault`` and go on (a step table's next step).

    A person must clear every fault raised for someone's safety (an e-stop, a pressure or force
    limit, a device that rebooted or whose watchdog tripped, the software's own failure) and
    every fault on real pumps: no experiment, calibration, bring-up, sweep or CLI command clears
    one. On a simulated robot a procedure may step past the rest (a bad or late reading), and
    with ``--allow-faults`` (``allow_faults=True``) past the limit faults too."""
    return bool(_core.may_step_past(fault, simulated=simulated, allow_faults=allow_faults))
