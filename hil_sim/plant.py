"""Flexible-joint arm plant: Spong's reduced model on a tree of links loaded with Pinocchio.

    M(q) q'' + C(q, q') q' + g(q) = tau_J + tau_ext + tau_stop - tau_f,link(q')
    B theta'' + tau_J            = tau_m - tau_f,motor(theta')
    tau_J = K (theta - q) + D (theta' - q')

theta is the motor angle divided by the gear ratio N (link-side units), B the
reflected rotor inertia N^2 J_rotor, tau_m the link-side motor torque. The link
side is the articulated-body algorithm (arm_description/rbd.py, checked against
Pinocchio's) with the contact forces passed as external spatial forces; the
rotor side is diagonal. Friction is viscous plus Coulomb smoothed
by tanh(v / v_smooth); joint limits are one-sided spring-damper end stops that
never pull. A locked brake holds the rotor (theta' = 0).

The whole control tick runs as one compiled kernel (hil_sim/kernels.py, on the rigid-body kernels of
arm_description/rbd.py); this class prepares its flat arrays once and names them.

Integration: classic RK4 with `substeps` steps per control tick (default 2 at
1 kHz, h = 0.5 ms). The highest mode of the default 7-DoF arm (wrist rotor
against link 7, about 650 rad/s) then has omega*h = 0.33, where RK4's
amplitude error per step is ~(omega h)^6/144 = 8e-6; the energy tests
(tests/test_plant_physics.py, table in docs/PLANT.md) measure the drift this
gives over 10 s. One substep is refused for that arm by `check_integrable`
(the Coulomb smoothing slope of joint 7: damping*h = 2.35).
Transient body regions carry their own state (displacement and speed along
the contact normal), integrated in the same RK4 step.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from . import kernels as kn
from .contacts import Contact, ForceProfile, LinkPoint, SphereContact
from arm_description import Robot, rbd


@dataclass
class ContactTruth:
    """Ground truth of one contact or scripted force after a tick."""

    name: str
    link: int
    force_N: np.ndarray = field(default_factory=lambda: np.zeros(3))
    force_mag_N: float = 0.0  # |force_N|, the truth kernel's (read every tick by the run: kept, not recomputed)
    in_contact: bool = False
    onset_s: float | None = None  # first onset
    release_s: float | None = None  # last release
    peak_force_N: float = 0.0


class FlexibleJointPlant:
    """The arm's physics. `step(dt_s, tau_m_Nm, brake)` advances one control tick."""

    def __init__(self, robot: Robot, contacts: list[Contact] | tuple = (), forces: list[ForceProfile] | tuple = (),
                 substeps: int = 2, gravity: bool = True, end_stops: bool = True,
                 stop_stiffness_Nm_rad: float = 2.0e4, stop_damping_Nms_rad: float = 50.0,
                 coulomb_smooth_rad_s: float = 0.01, integrator: str = "rk4"):
        if integrator not in ("rk4", "euler"):
            raise ValueError(f"integrator {integrator!r}: expected 'rk4' or 'euler'")
        self.robot = robot
        self.model = robot.model.copy()
        if not gravity:
            self.model.gravity.linear = np.zeros(3)
        self.n = n = self.model.nv
        self.contacts = list(contacts)
        self.forces = list(forces)
        for c in self.contacts + [f for f in self.forces if f.point is not None]:
            self._attach(c.point, c.name)
        self.data = self.model.createData()  # Pinocchio's, for the tests' oracle and energy_J
        self.kdata = self.model.createData()
        self.substeps = int(substeps)
        self.K = robot.array("stiffness_Nm_rad")
        self.D = robot.array("damping_Nms_rad")
        self.B = robot.array("B_kgm2")
        self.q_min = robot.array("q_min_rad")
        self.q_max = robot.array("q_max_rad")
        self.fc_link = robot.array("friction_coulomb_link_Nm")
        self.end_stops = end_stops
        self.k_stop = float(stop_stiffness_Nm_rad)
        self.d_stop = float(stop_damping_Nms_rad)
        self.v_smooth = float(coulomb_smooth_rad_s)
        self.integrator = integrator
        # state x = [P, V]: P = (q, theta, one displacement per transient body region), V = its rates
        self.body_index = {}
        k = 2 * n
        for c in self.contacts:
            if getattr(c, "has_state", False):
                self.body_index[c.name] = k
                k += 1
        self.npos = k
        self.x = np.zeros(2 * k)
        self._bodies = [(c, self.body_index[c.name]) for c in self.contacts if c.name in self.body_index]
        self.flat = rbd.FlatModel.from_pinocchio(self.model)
        self.work = rbd.Work(n)
        self._build_arrays()
        self.t_s = 0.0
        self.truth = {c.name: ContactTruth(c.name, c.point.link) for c in self.contacts}
        for f in self.forces:
            self.truth[f.name] = ContactTruth(f.name, f.point.link if f.point else f.joint)
        self._truth_order = [self.truth[c.name] for c in self.contacts + self.forces]
        # a torque on a joint has no force vector: its |force_N| is 0 (in_contact still says it acts)
        self._truth_has_force = [True] * len(self.contacts) + [f.point is not None for f in self.forces]
        self._tau_ext = np.zeros(n)
        self.tau_ext_Nm = np.zeros(n)  # true external joint torque at the end of the last tick

    # ---- setup
    def _build_arrays(self) -> None:
        """The kernel's constants and work arrays (layouts in hil_sim/kernels.py), once."""
        n, rb = self.n, self.robot
        pj = np.zeros((n, kn.PJ_COLS))
        pj[:, kn.K_], pj[:, kn.D_], pj[:, kn.B_] = self.K, self.D, self.B
        pj[:, kn.FVL] = rb.array("friction_viscous_link_Nms_rad")
        pj[:, kn.FCL] = self.fc_link
        pj[:, kn.FVM] = rb.array("friction_viscous_motor_Nms_rad")
        pj[:, kn.FCM] = rb.array("friction_coulomb_motor_Nm")
        pj[:, kn.QMIN], pj[:, kn.QMAX] = self.q_min, self.q_max
        self._pj = pj
        pc = np.zeros(kn.PC_LEN)
        pc[kn.INV_VS] = 1.0 / self.v_smooth
        pc[kn.K_STOP], pc[kn.D_STOP] = self.k_stop, self.d_stop
        pc[kn.END_STOPS] = 1.0 if self.end_stops else 0.0
        pc[kn.INTEGRATOR] = 0.0 if self.integrator == "rk4" else 1.0
        self._pc = pc
        nc, nf = len(self.contacts), len(self.forces)
        self._ci = np.full((nc, 3), -1, dtype=np.int64)
        self._cf = np.zeros((nc, kn.CF_COLS))
        for k, c in enumerate(self.contacts):
            row = self._cf[k]
            self._ci[k, kn.BODY] = c.point.link - 1
            row[kn.OFF:kn.OFF + 3] = c.point.offset_m
            if isinstance(c, SphereContact):
                self._ci[k, kn.KIND] = kn.SPHERE
                row[kn.SURF:kn.SURF + 3] = c.center_m
                row[kn.RAD] = c.radius_m
            else:
                self._ci[k, kn.KIND] = kn.PLANE
                row[kn.SURF:kn.SURF + 3] = c.surface_m
                row[kn.NRM:kn.NRM + 3] = c.normal
            row[kn.KC], row[kn.DC] = c.stiffness_N_m, c.damping_Ns_m
            if c.name in self.body_index:
                self._ci[k, kn.STATE] = self.body_index[c.name]
                row[kn.KRET], row[kn.DRET] = c.return_stiffness_N_m, c.return_damping_Ns_m
                row[kn.MASS] = c.region.mass_kg
            else:
                row[kn.MASS] = 1.0  # unused: no state
        self._fi = np.full((nf, 3), -1, dtype=np.int64)
        self._ff = np.zeros((nf, kn.FF_COLS))
        shapes = {"step": kn.STEP, "ramp": kn.RAMP, "pulse": kn.PULSE}
        for k, f in enumerate(self.forces):
            if f.shape not in shapes:
                raise ValueError(f"{f.name}: shape {f.shape!r}: expected one of {', '.join(shapes)}")
            self._fi[k, kn.SHAPE] = shapes[f.shape]
            self._ff[k, kn.START], self._ff[k, kn.AMP], self._ff[k, kn.DUR] = f.start_s, f.amplitude, f.duration_s
            if f.joint:
                self._fi[k, kn.FJOINT] = f.joint - 1
            else:
                self._fi[k, kn.FBODY] = f.point.link - 1
                self._ff[k, kn.FOFF:kn.FOFF + 3] = f.point.offset_m
                self._ff[k, kn.FDIR:kn.FDIR + 3] = f.direction
        self._u = np.zeros((4, n))
        self._no_brake = np.zeros(n)  # plant_inputs' brake argument when the brakes are kept
        self._u[1] = 1.0  # rotors free
        self._sv = np.zeros(kn.SV_LEN)
        self._ws = np.zeros((5, 2 * self.npos))
        self._wn = np.zeros((2, n))
        self._wf = np.zeros((n + 1, 6))
        self._truth_F = np.zeros((nc + nf, 3))
        self._truth_mag = np.zeros(nc + nf)

    def _mass_matrix(self, q_rad: np.ndarray) -> np.ndarray:
        M = np.zeros((self.n, self.n))
        fm = self.flat
        rbd.crba(fm.mi, fm.mf, np.ascontiguousarray(q_rad, dtype=float), *self.work.arrays[:3], M)
        return M

    def stability_margins(self, q_rad: np.ndarray, dt_s: float) -> dict[str, np.ndarray]:
        """Per joint at configuration q: omega*h of the free-rotor spring mode and the damping rate * h.

        RK4 is stable for omega*h < 2.8 on the imaginary axis and rate*h < 2.78 on the real one; the
        energy test's accuracy holds for omega*h below about 0.4 (docs/PLANT.md).
        """
        M = self._mass_matrix(q_rad)
        inv = 1.0 / np.diag(M) + 1.0 / self.B
        h = dt_s / self.substeps
        return dict(omega_h=np.sqrt(self.K * inv) * h, damping_h=(self.D + self.fc_link / self.v_smooth) * inv * h)

    def check_integrable(self, q_rad: np.ndarray, dt_s: float) -> None:
        """Raise ValueError naming the joint when the chosen substeps cannot integrate this robot."""
        m = self.stability_margins(q_rad, dt_s)
        for j in range(self.n):
            if m["omega_h"][j] > 1.0 or m["damping_h"][j] > 2.0:
                need = int(np.ceil(self.substeps * max(m["omega_h"][j] / 1.0, m["damping_h"][j] / 2.0)))
                raise ValueError(
                    f"joint {j + 1}: {self.substeps} substeps per {dt_s * 1e3:g} ms tick cannot integrate its "
                    f"spring/damping (omega*h = {m['omega_h'][j]:.2f}, damping*h = {m['damping_h'][j]:.2f}); "
                    f"use substeps >= {need}")

    def _attach(self, point: LinkPoint, name: str) -> None:
        if not 1 <= point.link <= self.model.nv:
            raise ValueError(f"{name}: link {point.link} outside 1..{self.model.nv}")
        point.frame_id = self.model.addFrame(pin.Frame(
            f"contact_{name}", point.link, 0, pin.SE3(np.eye(3), np.asarray(point.offset_m, float)),
            pin.FrameType.OP_FRAME))

    @property
    def q(self) -> np.ndarray:
        return self.x[: self.n]

    @property
    def theta(self) -> np.ndarray:
        return self.x[self.n: 2 * self.n]

    @property
    def dq(self) -> np.ndarray:
        return self.x[self.npos: self.npos + self.n]

    @property
    def dtheta(self) -> np.ndarray:
        return self.x[self.npos + self.n: self.npos + 2 * self.n]

    @property
    def tau_m_Nm(self) -> np.ndarray:
        """The motor torques acting now."""
        return self._u[0].copy()

    @property
    def free(self) -> np.ndarray:
        """1 where the rotor turns, 0 where the brake locks it."""
        return self._u[1].copy()

    def gravity_Nm(self, q: np.ndarray) -> np.ndarray:
        g = np.zeros(self.n)
        fm = self.flat
        rbd.gravity(fm.mi, fm.mf, fm.grav, np.ascontiguousarray(q, dtype=float), *self.work.arrays[:3], g)
        return g

    def set_state(self, q_rad, theta_rad=None, dq_rad_s=None, dtheta_rad_s=None) -> None:
        """Set the state; theta defaults to the static equilibrium q + K^-1 g(q)."""
        n, npos = self.n, self.npos
        q = np.asarray(q_rad, float)
        self.x[:] = 0.0
        self.x[:n] = q
        self.x[n:2 * n] = q + self.gravity_Nm(q) / self.K if theta_rad is None else theta_rad
        self.x[npos:npos + n] = 0.0 if dq_rad_s is None else dq_rad_s
        self.x[npos + n:npos + 2 * n] = 0.0 if dtheta_rad_s is None else dtheta_rad_s

    # ---- dynamics
    def _args(self):
        fm = self.flat
        return (fm.mi, fm.mf, fm.grav, self._pj, self._pc, self._ci, self._cf, self._fi, self._ff)

    def derivative(self, t: float, x: np.ndarray) -> np.ndarray:
        """x' = [V, accelerations of q, theta and the body displacements] at (t, x), as a new array."""
        out = np.zeros(2 * self.npos)
        kn.plant_derivative(*self._args(), self._u, float(t), np.ascontiguousarray(x, dtype=float).copy(), out,
                            *self.work.arrays, self._wn, self._wf)
        return out

    def step(self, dt_s: float, tau_m_Nm: np.ndarray | None = None, brake: np.ndarray | None = None,
             delay_s: float = 0.0) -> None:
        """Advance one control tick of dt_s; the motor torques are held (zero-order hold).

        New torques and brake states take effect `delay_s` into the tick (rounded up to a substep
        boundary): the bus and driver latency between the sensor sample and the command's effect.
        """
        u, sv = self._u, self._sv
        sv[kn.PENDING] = 0.0
        if tau_m_Nm is not None or brake is not None:
            tau = u[0].copy() if tau_m_Nm is None else np.ascontiguousarray(tau_m_Nm, dtype=float)
            kn.plant_inputs(u, sv, tau, self._no_brake if brake is None else np.ascontiguousarray(brake, dtype=float),
                            brake is None, float(delay_s))
        arrays = self.tick_arrays
        kn.plant_tick(*arrays[:12], float(self.t_s), float(dt_s), self.substeps, *arrays[12:])
        self.ticked(dt_s)

    @property
    def tick_arrays(self) -> tuple:
        """kernels.plant_tick's arrays: those before (t_s, dt_s, substeps), then those after."""
        return (*self._args(), self.x, self._u, self._sv, self._ws, *self.work.arrays, self._wn, self._wf,
                self._truth_F, self._truth_mag, self._tau_ext)

    def ticked(self, dt_s: float) -> None:
        """The bookkeeping after plant_tick ran one tick (here or inside a larger kernel): time, truth."""
        self.t_s = self.t_s + dt_s
        self._record_truth()

    def effective_delay_s(self, dt_s: float, delay_s: float) -> float:
        """When into a tick of dt_s inputs given with delay_s take effect: the first substep boundary at or
        after it (dt_s: the next tick)."""
        return kn.effective_delay(float(dt_s), float(delay_s), self.substeps)

    # ---- ground truth
    def update_truth(self) -> None:
        """The ground truth at the current state and time (step does this after every tick)."""
        kn.truth(self.flat.mi, self.flat.mf, self._ci, self._cf, self._fi, self._ff, self.x, float(self.t_s),
                 *self.work.arrays[:3], self._wf[self.n], self._truth_F, self._truth_mag, self._tau_ext)
        self._record_truth()

    def _record_truth(self) -> None:
        t = self.t_s
        self.tau_ext_Nm = self._tau_ext.copy()  # a new array per tick: a consumer may keep the last one
        for k, tr in enumerate(self._truth_order):
            mag = float(self._truth_mag[k])
            tr.force_N = self._truth_F[k].copy()
            tr.force_mag_N = mag if self._truth_has_force[k] else 0.0
            was = tr.in_contact
            tr.in_contact = mag > 1e-9
            if tr.in_contact and not was and tr.onset_s is None:
                tr.onset_s = t
            if was and not tr.in_contact:
                tr.release_s = t
            if mag > tr.peak_force_N:
                tr.peak_force_N = mag

    def joint_torques_of_force(self, link: int, p_world: np.ndarray, F_world: np.ndarray) -> np.ndarray:
        """J_p^T F at the current state for a world force F at world point p on `link` (1..n)."""
        fm = self.flat
        rbd.placements(fm.mi, fm.mf, np.ascontiguousarray(self.q), *self.work.arrays[:3])
        tau = np.zeros(self.n)
        px, py, pz = (float(v) for v in p_world)
        fx, fy, fz = (float(v) for v in F_world)
        rbd.force_torques(fm.mi, self.work.vec, link - 1, px, py, pz, fx, fy, fz, tau)
        return tau

    def energy_J(self) -> dict[str, float]:
        """Link kinetic + potential, rotor kinetic, spring, end-stop and contact/body energies."""
        q, th, dq, dth = self.q, self.theta, self.dq, self.dtheta
        ke = pin.computeKineticEnergy(self.model, self.data, q, dq)
        pe = pin.computePotentialEnergy(self.model, self.data, q)
        rotor = 0.5 * float(np.sum(self.B * dth ** 2))
        spring = 0.5 * float(np.sum(self.K * (th - q) ** 2))
        stop = 0.0
        if self.end_stops:
            stop = 0.5 * self.k_stop * float(np.sum(np.maximum(q - self.q_max, 0) ** 2 + np.minimum(q - self.q_min, 0) ** 2))
        body = 0.0
        for c, k in self._bodies:
            body += 0.5 * c.region.mass_kg * self.x[self.npos + k] ** 2 + 0.5 * c.return_stiffness_N_m * self.x[k] ** 2
        return dict(link_kinetic=ke, potential=pe, rotor_kinetic=rotor, spring=spring, end_stop=stop, body=body,
                    total=ke + pe + rotor + spring + stop + body)
