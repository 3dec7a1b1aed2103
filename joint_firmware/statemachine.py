"""The reflex state machine: an explicit transition table, guards as pure functions.

Every (state, event) pair is either a transition (possibly guarded) or listed
as ignored; `_check_complete` proves at import that none is forgotten, and
tests/test_statemachine.py walks all of them.

Legal exits, per state:
- INIT:        SENSORS_READY -> DISABLED; FAULT -> FAULT
- DISABLED:    ENABLE -> OPERATIONAL; FAULT -> FAULT
- OPERATIONAL: CONTACT_ON -> CONTACT; COLLISION -> REACTION (if the strategy reacts);
               DISABLE -> DISABLED; FAULT -> FAULT
- CONTACT:     CONTACT_OFF -> OPERATIONAL; COLLISION -> REACTION (if the strategy reacts);
               DISABLE -> DISABLED; FAULT -> FAULT
- REACTION:    REACTION_DONE -> HOLD; DISABLE -> DISABLED; FAULT -> FAULT
- HOLD:        ACK -> OPERATIONAL; AUTO_RECOVER -> OPERATIONAL (if enabled by parameter);
               DISABLE -> DISABLED; FAULT -> FAULT
- FAULT:       RESET -> INIT (if the fault's cause is gone)
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

from .protocol import State, Strategy


class Event(enum.Enum):
    SENSORS_READY = "sensors_ready"
    ENABLE = "enable"
    DISABLE = "disable"
    CONTACT_ON = "contact_on"
    CONTACT_OFF = "contact_off"
    COLLISION = "collision"
    REACTION_DONE = "reaction_done"
    ACK = "ack"
    AUTO_RECOVER = "auto_recover"
    FAULT = "fault"
    RESET = "reset"


@dataclass(frozen=True)
class Context:
    """What guards may look at: plain values, no firmware internals."""

    strategy: int = int(Strategy.REFLEX)
    auto_recovery: bool = False
    fault_active: bool = False  # a fault condition is still present


Guard = Callable[[Context], bool]


def strategy_reacts(ctx: Context) -> bool:
    return ctx.strategy != Strategy.NONE


def auto_recovery_enabled(ctx: Context) -> bool:
    return ctx.auto_recovery


def fault_cleared(ctx: Context) -> bool:
    return not ctx.fault_active


@dataclass(frozen=True)
class Transition:
    target: State
    guard: Guard | None = None


S, E, T = State, Event, Transition

TRANSITIONS: dict[tuple[State, Event], Transition] = {
    (S.INIT, E.SENSORS_READY): T(S.DISABLED),
    (S.INIT, E.FAULT): T(S.FAULT),
    (S.DISABLED, E.ENABLE): T(S.OPERATIONAL),
    (S.DISABLED, E.FAULT): T(S.FAULT),
    (S.OPERATIONAL, E.CONTACT_ON): T(S.CONTACT),
    (S.OPERATIONAL, E.COLLISION): T(S.REACTION, strategy_reacts),
    (S.OPERATIONAL, E.DISABLE): T(S.DISABLED),
    (S.OPERATIONAL, E.FAULT): T(S.FAULT),
    (S.CONTACT, E.CONTACT_OFF): T(S.OPERATIONAL),
    (S.CONTACT, E.COLLISION): T(S.REACTION, strategy_reacts),
    (S.CONTACT, E.DISABLE): T(S.DISABLED),
    (S.CONTACT, E.FAULT): T(S.FAULT),
    (S.REACTION, E.REACTION_DONE): T(S.HOLD),
    (S.REACTION, E.DISABLE): T(S.DISABLED),
    (S.REACTION, E.FAULT): T(S.FAULT),
    (S.HOLD, E.ACK): T(S.OPERATIONAL),
    (S.HOLD, E.AUTO_RECOVER): T(S.OPERATIONAL, auto_recovery_enabled),
    (S.HOLD, E.DISABLE): T(S.DISABLED),
    (S.HOLD, E.FAULT): T(S.FAULT),
    (S.FAULT, E.RESET): T(S.INIT, fault_cleared),
}

# Pairs that leave the state as it is, listed per state on purpose (no default branch): a new Event
# breaks the import until every state says what it does with it. E.g. ENABLE while operational is a
# no-op, a contact appearing during a reaction changes nothing, FAULT while in FAULT keeps the first cause.
_IGNORE: dict[State, set[Event]] = {
    S.INIT: {E.ENABLE, E.DISABLE, E.CONTACT_ON, E.CONTACT_OFF, E.COLLISION, E.REACTION_DONE, E.ACK,
             E.AUTO_RECOVER, E.RESET},
    S.DISABLED: {E.SENSORS_READY, E.DISABLE, E.CONTACT_ON, E.CONTACT_OFF, E.COLLISION, E.REACTION_DONE, E.ACK,
                 E.AUTO_RECOVER, E.RESET},
    S.OPERATIONAL: {E.SENSORS_READY, E.ENABLE, E.CONTACT_OFF, E.REACTION_DONE, E.ACK, E.AUTO_RECOVER, E.RESET},
    S.CONTACT: {E.SENSORS_READY, E.ENABLE, E.CONTACT_ON, E.REACTION_DONE, E.ACK, E.AUTO_RECOVER, E.RESET},
    S.REACTION: {E.SENSORS_READY, E.ENABLE, E.CONTACT_ON, E.CONTACT_OFF, E.COLLISION, E.ACK, E.AUTO_RECOVER,
                 E.RESET},
    S.HOLD: {E.SENSORS_READY, E.ENABLE, E.CONTACT_ON, E.CONTACT_OFF, E.COLLISION, E.REACTION_DONE, E.RESET},
    S.FAULT: {E.SENSORS_READY, E.ENABLE, E.DISABLE, E.CONTACT_ON, E.CONTACT_OFF, E.COLLISION, E.REACTION_DONE,
              E.ACK, E.AUTO_RECOVER, E.FAULT},
}
IGNORED: frozenset[tuple[State, Event]] = frozenset((s, e) for s, es in _IGNORE.items() for e in es)

# States in which the motors are powered (safety parameters are locked, heartbeat is supervised).
ENABLED_STATES = frozenset({S.OPERATIONAL, S.CONTACT, S.REACTION, S.HOLD})


def _check_complete() -> None:
    for s in State:
        for e in Event:
            if ((s, e) in TRANSITIONS) == ((s, e) in IGNORED):
                raise AssertionError(f"state machine: ({s.name}, {e.name}) must be exactly one of a "
                                     "transition or ignored")


_check_complete()


class StateMachine:
    def __init__(self) -> None:
        self.state = State.INIT
        self.history: list[tuple[int, State]] = [(0, State.INIT)]

    def fire(self, event: Event, ctx: Context, tick: int = 0) -> bool:
        """Apply `event`; True when the state changed."""
        tr = TRANSITIONS.get((self.state, event))
        if tr is None or (tr.guard is not None and not tr.guard(ctx)):
            return False
        if tr.target is self.state:
            return False
        self.state = tr.target
        self.history.append((tick, tr.target))
        return True
