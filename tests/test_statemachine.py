"""The reflex state machine: every (state, event) pair walked, against the table's written intent."""
from __future__ import annotations

import itertools

import pytest

from joint_firmware.protocol import State, Strategy
from joint_firmware.statemachine import (IGNORED, TRANSITIONS, Context, Event, StateMachine, _IGNORE,
                                         auto_recovery_enabled, fault_cleared, strategy_reacts)

# The intent, written independently of the table: (state, event) -> target when the guard allows it.
EXPECTED = {
    (State.INIT, Event.SENSORS_READY): State.DISABLED,
    (State.DISABLED, Event.ENABLE): State.OPERATIONAL,
    (State.OPERATIONAL, Event.CONTACT_ON): State.CONTACT,
    (State.OPERATIONAL, Event.COLLISION): State.REACTION,
    (State.OPERATIONAL, Event.DISABLE): State.DISABLED,
    (State.CONTACT, Event.CONTACT_OFF): State.OPERATIONAL,
    (State.CONTACT, Event.COLLISION): State.REACTION,
    (State.CONTACT, Event.DISABLE): State.DISABLED,
    (State.REACTION, Event.REACTION_DONE): State.HOLD,
    (State.REACTION, Event.DISABLE): State.DISABLED,
    (State.HOLD, Event.ACK): State.OPERATIONAL,
    (State.HOLD, Event.AUTO_RECOVER): State.OPERATIONAL,
    (State.HOLD, Event.DISABLE): State.DISABLED,
    (State.FAULT, Event.RESET): State.INIT,
}
for s in State:
    if s is not State.FAULT:
        EXPECTED[(s, Event.FAULT)] = State.FAULT  # every state but FAULT itself goes to FAULT

PERMISSIVE = Context(strategy=int(Strategy.REFLEX), auto_recovery=True, fault_active=False)
BLOCKING = Context(strategy=int(Strategy.NONE), auto_recovery=False, fault_active=True)


@pytest.mark.parametrize("state, event", list(itertools.product(State, Event)))
def test_every_state_event_pair(state, event):
    sm = StateMachine()
    sm.state = state
    sm.fire(event, PERMISSIVE)
    assert sm.state is EXPECTED.get((state, event), state)
    # with every guard closed, only unguarded transitions happen
    sm = StateMachine()
    sm.state = state
    sm.fire(event, BLOCKING)
    guarded = TRANSITIONS.get((state, event))
    if guarded is not None and guarded.guard is not None:
        assert sm.state is state
    else:
        assert sm.state is EXPECTED.get((state, event), state)


def test_every_pair_is_exactly_one_of_transition_or_ignored_and_each_state_says_so_explicitly():
    for s, e in itertools.product(State, Event):
        assert ((s, e) in TRANSITIONS) != ((s, e) in IGNORED)
    assert set(_IGNORE) == set(State)


def test_guards():
    assert not strategy_reacts(Context(strategy=int(Strategy.NONE)))
    assert all(strategy_reacts(Context(strategy=int(s))) for s in Strategy if s is not Strategy.NONE)
    assert auto_recovery_enabled(Context(auto_recovery=True)) and not auto_recovery_enabled(Context())
    assert fault_cleared(Context(fault_active=False)) and not fault_cleared(Context(fault_active=True))


def test_history_records_each_change_with_its_tick():
    sm = StateMachine()
    sm.fire(Event.SENSORS_READY, PERMISSIVE, tick=3)
    sm.fire(Event.ENABLE, PERMISSIVE, tick=7)
    sm.fire(Event.ENABLE, PERMISSIVE, tick=8)  # ignored: no entry
    assert sm.history == [(0, State.INIT), (3, State.DISABLED), (7, State.OPERATIONAL)]
