"""ISO/TS 15066:2016 Annex A body-region data (Table A.2 and the effective masses of A.3).

F_qs: maximum permissible quasi-static force (N); the transient limit is twice
that, except for skull/forehead and face where no transient contact is
permitted (the limit then stays at the quasi-static value).
k: effective spring constant (N/mm in the standard; N/m here).
m: effective mass of the body region (kg).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BodyRegion:
    key: str
    label: str
    force_qs_N: float
    stiffness_N_m: float
    mass_kg: float
    transient_allowed: bool = True

    @property
    def force_transient_N(self) -> float:
        return 2.0 * self.force_qs_N if self.transient_allowed else self.force_qs_N

    def permissible_speed_m_s(self, robot_mass_kg: float) -> float:
        """The permissible relative speed against this region for a robot's effective mass
        (kernels.permissible_speed, which the speed limiter uses: this module stays free of compiled code,
        the parameter table imports it)."""
        from .kernels import permissible_speed
        return permissible_speed(self.force_transient_N, self.stiffness_N_m, self.mass_kg, float(robot_mass_kg))


def _r(key, label, F, k_N_mm, m, transient=True):
    return BodyRegion(key, label, float(F), float(k_N_mm) * 1000.0, float(m), transient)


REGIONS: dict[str, BodyRegion] = {r.key: r for r in (
    _r("skull", "skull/forehead", 130, 150, 4.4, transient=False),
    _r("face", "face", 65, 75, 4.4, transient=False),
    _r("neck", "neck", 150, 50, 1.2),
    _r("back", "back/shoulders", 210, 35, 40),
    _r("chest", "chest", 140, 25, 40),
    _r("abdomen", "abdomen", 110, 10, 40),
    _r("pelvis", "pelvis", 180, 25, 40),
    _r("upper_arm", "upper arm/elbow", 150, 30, 3),
    _r("lower_arm", "lower arm/wrist", 160, 40, 2),
    _r("hand", "hands/fingers", 140, 75, 0.6),
    _r("thigh", "thighs/knees", 220, 50, 75),
    _r("lower_leg", "lower legs", 130, 60, 75),
)}
