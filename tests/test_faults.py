"""The DTC table against the DBC, and FaultMonitor's J1939-73 bookkeeping."""

import re

import pytest

from service.can import j1939, load_database
from service.can.faults import OCCURRENCE_MAX, ActiveDtc, Fault, FaultMonitor, Lamps


def test_faults_equal_the_dbc_dm1_comment():
    dm1 = load_database().message("DM1")
    assert dm1.comment is not None
    listed = {
        int(spn): (label.upper().replace(" ", "_"), int(fmi))
        for spn, label, fmi in re.findall(r"(\d{6}) ([A-Za-z0-9 ]+?) \(FMI (\d+)\)", dm1.comment)
    }
    assert listed == {f.spn: (f.name, f.fmi) for f in Fault}
    # the DBC's SpnLow value table names every manufacturer SPN (SpnHigh = 7)
    choices = dm1.signal("SpnLow").choices
    for f in Fault:
        low, high = j1939.split_spn(f.spn)
        assert high == 7
        assert choices[low].lower() == f.name.replace("_", "").lower()


def test_occurrences_count_activations_and_persist_across_them():
    m = FaultMonitor()
    assert m.active_dtcs == () and m.lamps == Lamps(0, 0, 0, 0)
    assert m.update(0.0, {Fault.E2E_FAILURE: True}) is True
    assert m.update(0.01, {Fault.E2E_FAILURE: True}) is False  # still active: no change
    assert m.active_dtcs == (ActiveDtc(520194, 19, 1, 0.0),)
    assert m.lamps == Lamps(mil=0, red_stop=0, amber_warning=1, protect=0)
    assert m.update(0.5, {Fault.E2E_FAILURE: False}) is True
    assert m.active_dtcs == () and m.lamps.amber_warning == 0
    assert m.occurrences(Fault.E2E_FAILURE) == 1  # kept while inactive
    assert m.update(2.0, {Fault.E2E_FAILURE: True}) is True
    assert m.active_dtcs == (ActiveDtc(520194, 19, 2, 2.0),)
    assert m.update(3.0, {Fault.E2E_FAILURE: False}) is True
    assert m.update(3.1, {Fault.E2E_FAILURE: False}) is False
    assert m.occurrences(Fault.BODY_MOTION_TIMEOUT) == 0


def test_faults_are_independent_and_listed_in_enum_order():
    m = FaultMonitor()
    m.update(0.0, {Fault.IMPLAUSIBLE_INPUT: True})
    m.update(1.0, {Fault.LEVEL_SENSOR_TIMEOUT: True})  # a fault not in the mapping keeps its state
    assert m.active_faults == (Fault.LEVEL_SENSOR_TIMEOUT, Fault.IMPLAUSIBLE_INPUT)
    assert [d.since_s for d in m.active_dtcs] == [1.0, 0.0]
    assert m.update(2.0, {Fault.IMPLAUSIBLE_INPUT: False, Fault.LEVEL_SENSOR_TIMEOUT: True})
    assert m.active_faults == (Fault.LEVEL_SENSOR_TIMEOUT,)
    assert m.lamps.amber_warning == 1


def test_occurrence_count_saturates_at_126():
    m = FaultMonitor()
    for k in range(200):
        m.update(2.0 * k, {Fault.OBSERVER_DIVERGENCE: True})
        if k == OCCURRENCE_MAX - 1:
            assert m.active_dtcs[0].occurrences == 126
        m.update(2.0 * k + 1, {Fault.OBSERVER_DIVERGENCE: False})
    assert m.update(400.0, {Fault.OBSERVER_DIVERGENCE: True})
    assert m.active_dtcs[0].occurrences == 126
    assert m.occurrences(Fault.OBSERVER_DIVERGENCE) == 126


@pytest.mark.parametrize("fault", list(Fault))
def test_fault_fields(fault):
    assert 520192 <= fault.spn <= j1939.SPN_MAX
    assert 0 <= fault.fmi <= 31
