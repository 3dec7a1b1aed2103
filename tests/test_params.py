"""The parameter table: declared once, consistent, and the generated doc kept in step."""
from pathlib import Path

import pytest

from joint_firmware import params
from joint_firmware.params import Kind, Write

ROOT = Path(__file__).resolve().parents[1]


def test_generated_parameter_doc_is_in_step_with_the_table():
    assert (ROOT / "docs" / "PARAMETERS.md").read_text() == params.markdown(), \
        "run `make docs` (python -m joint_firmware.params --markdown > docs/PARAMETERS.md)"


def test_every_default_lies_in_its_own_range_and_indices_are_unique():
    assert len({p.index for p in params.TABLE}) == len(params.TABLE)
    for p in params.TABLE:
        assert p.check(p.default) is None, p.name
        assert p.minimum <= p.maximum
        assert 0 <= p.index <= 0xFFFF


def test_the_table_covers_what_the_firmware_needs():
    for j in range(1, 8):
        for base in ("k_obs_1_s", "contact_accel_Nm", "contact_nominal_Nm", "collision_accel_Nm",
                     "collision_nominal_Nm", "kp_Nm_rad", "kd_Nms_rad", "tau_max_Nm"):
            assert f"{base}_j{j}" in params.BY_NAME
    for name in ("debounce_samples", "reflex_strategy", "k_reflex", "sensor_timeout_cycles",
                 "deflection_limit_rad", "telemetry_period_ticks", "heartbeat_timeout_ms"):
        assert name in params.BY_NAME


def test_safety_parameters_may_not_be_written_while_operational():
    for base in ("k_obs_1_s_j1", "collision_nominal_Nm_j4", "sensor_timeout_cycles", "deflection_limit_rad",
                 "tau_max_Nm_j7"):
        assert params.BY_NAME[base].write is Write.NOT_OPERATIONAL


def test_check_reports_the_allowed_range():
    p = params.BY_NAME["debounce_samples"]
    assert "outside the allowed range [1, 50]" in p.check(99)
    assert "not a whole number" in p.check(2.5)
    assert "NaN" in p.check(float("nan"))
    assert params.lookup("0x0200") is p and params.lookup(0x0200) is p
    with pytest.raises(KeyError):
        params.lookup("no_such_param")


def test_franka_thresholds_are_the_defaults():
    assert params.per_joint(params.defaults(), "collision_accel_Nm", 7) == [20, 20, 18, 18, 16, 14, 12]
    assert params.BY_NAME["reflex_strategy"].kind is Kind.ENUM
