"""Flexible-joint arm plant: Spong's reduced model on a Pinocchio link chain.

    M(q) q'' + C(q, q') q' + g(q) = tau_J + tau_ext + tau_stop - tau_f,link(q')
    B theta'' + tau_J            = tau_m - tau_f,motor(theta')
    tau_J = K (theta - q) + D (theta' - q')

theta is the motor angle divided by the gear ratio N (link-side units), B the
reflected rotor inertia N^2 J_rotor, tau_m the link-side motor torque. The link
side is Pinocchio's ABA with the contact forces passed as external spatial
forces; the rotor side is diagonal. Friction is viscous plus Coulomb smoothed
by tanh(v / v_smooth); joint limits are one-sided spring-damper end stops that
never pull. A locked brake holds the rotor (theta' = 0).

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

import math

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .contacts import Contact, ForceProfile, LinkPoint, SphereContact
from arm_description import Robot

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass
class ContactTruth:
    """Ground truth of one contact or scripted force after a tick."""

    name: str
    link: int
    force_N: np.ndarray = field(default_factory=lambda: np.zeros(3))
    in_contact: bool = False
    onset_s: float | None = None  # first onset
    release_s: float | None = None  # last release
    peak_force_N: float = 0.0

    @property
    def force_mag_N(self) -> float:
        return float(np.linalg.norm(self.force_N))


class FlexibleJointPlant:
    """The arm's physics. `step(dt_s, tau_m_Nm, brake)` advances one control tick."""

    def __init__(self, robot: Robot, contacts: list[Contact] | tuple = (), forces: list[ForceProfile] | tuple = (),
                 substeps: int = 2, gravity: bool = True, end_stops: bool = True,
                 stop_stiffness_Nm_rad: float = 2.0e4, stop_damping_Nms_rad: float = 50.0,
                 coulomb_smooth_rad_s: float = 0.01, integrator: str = "rk4"):
        self.robot = robot
        self.model = robot.model.copy()
        if not gravity:
            self.model.gravity.linear = np.zeros(3)
        self.n = n = self.model.nv
        self.contacts = list(contacts)
        self.forces = list(forces)
        for c in self.contacts + [f for f in self.forces if f.point is not None]:
            self._attach(c.point, c.name)
        self.data = self.model.createData()
        self.kdata = self.model.createData()  # kinematics of contact points, separate from ABA's
        self.substeps = int(substeps)
        self.K = robot.array("stiffness_Nm_rad")
        self.D = robot.array("damping_Nms_rad")
        self.B = robot.array("B_kgm2")
        self.fv_link = robot.array("friction_viscous_link_Nms_rad")
        self.fc_link = robot.array("friction_coulomb_link_Nm")
        self.fv_motor = robot.array("friction_viscous_motor_Nms_rad")
        self.fc_motor = robot.array("friction_coulomb_motor_Nm")
        self.has_friction = bool(np.any(self.fv_link) or np.any(self.fc_link) or np.any(self.fv_motor)
                                 or np.any(self.fc_motor))
        self.v_smooth = float(coulomb_smooth_rad_s)
        self._inv_vs = 1.0 / self.v_smooth
        self.q_min = robot.array("q_min_rad")
        self.q_max = robot.array("q_max_rad")
        self.end_stops = end_stops
        self._q_min_l, self._q_max_l = self.q_min.tolist(), self.q_max.tolist()
        self._stops_near: list[int] = []  # joints within reach of an end stop this tick
        self._q_mid = 0.5 * (self.q_max + self.q_min)
        self._q_half = 0.5 * (self.q_max - self.q_min) - 0.05
        self.k_stop = float(stop_stiffness_Nm_rad)
        self.d_stop = float(stop_damping_Nms_rad)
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
        self._refresh_body_consts()
        self._link_forces = [f for f in self.forces if f.point is not None]
        self._joint_forces = [f for f in self.forces if f.joint]
        self.integrator = integrator
        self._build_linear()
        self._build_buffers()
        self.t_s = 0.0
        self.tau_m_Nm = np.zeros(n)
        self.free = np.ones(n)  # 1 where the rotor turns, 0 where the brake locks it
        self._invB_free = 1.0 / self.B
        self._fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            self._fext.append(pin.Force.Zero())
        self._zero_force = pin.Force.Zero()
        self._fext_set: list[int] = []  # links whose entry in _fext is not zero
        self._parents = [int(i) for i in self.model.parents]
        self._near: list = []
        self._near_consts: list = []  # per near contact: (contact, frame id, plane or None, k, d, body index)
        self._pending = None
        self.truth = {c.name: ContactTruth(c.name, c.point.link) for c in self.contacts}
        for f in self.forces:
            self.truth[f.name] = ContactTruth(f.name, f.point.link if f.point else f.joint)
        self.tau_ext_Nm = np.zeros(n)  # true external joint torque at the end of the last tick

    # ---- setup
    def stability_margins(self, q_rad: np.ndarray, dt_s: float) -> dict[str, np.ndarray]:
        """Per joint at configuration q: omega*h of the free-rotor spring mode and the damping rate * h.

        RK4 is stable for omega*h < 2.8 on the imaginary axis and rate*h < 2.78 on the real one; the
        energy test's accuracy holds for omega*h below about 0.4 (docs/PLANT.md).
        """
        M = pin.crba(self.model, self.data, np.asarray(q_rad, float))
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

    def gravity_Nm(self, q: np.ndarray) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, float)).copy()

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
    def _contact_forces(self, t: float, x: np.ndarray):
        """World forces on the robot at each pressing contact and scripted link force; body forces.

        Entries are (contact, p, F, spatial force about the world origin): p the world point (array),
        F the world force (3 floats). A near contact that does not press makes no entry (its gap is all
        it costs), so a stage without any pressing contact runs the plain ABA. Plane contacts work in
        plain floats on the constants `_prepare_tick` took for this tick (a 3-vector numpy operation
        costs more than its arithmetic).
        """
        n, npos = self.n, self.npos
        model, kd = self.model, self.kdata
        q, dq = x[:n], x[npos:npos + n]
        pin.forwardKinematics(model, kd, q, dq)
        out = []
        body_force: dict[str, float] = {}
        for c, fid, plane, k_c, d_c, kb in self._near_consts:
            p = pin.updateFramePlacement(model, kd, fid).translation  # returns data.oMf[fid]
            px, py, pz = p.tolist()
            if plane is None:  # a sphere: its normal depends on where the point is
                nx, ny, nz = c.normal_at(p).tolist()
                gap, ds = c.gap_m(p), 0.0
            else:
                sx, sy, sz, nx, ny, nz = plane
                s, ds = (float(x[kb]), float(x[npos + kb])) if kb is not None else (0.0, 0.0)
                gap = (px - sx) * nx + (py - sy) * ny + (pz - sz) * nz - s
            if gap >= 0.0:
                continue
            vx, vy, vz = pin.getFrameVelocity(model, kd, fid, LWA).linear.tolist()
            f = -k_c * gap - d_c * (vx * nx + vy * ny + vz * nz - ds)
            if f <= 0.0:
                continue  # separating faster than the spring pushes: the damper never pulls
            out.append(self._entry(c, p, (f * nx, f * ny, f * nz)))
            if kb is not None:
                body_force[c.name] = f
        for fp in self._link_forces:
            p = pin.updateFramePlacement(model, kd, fp.point.frame_id).translation
            out.append(self._entry(fp, p, tuple((fp.value(t) * fp.direction).tolist())))
        return out, body_force

    @staticmethod
    def _entry(c, p: np.ndarray, F: tuple[float, float, float]) -> tuple:
        px, py, pz = p.tolist()
        fx, fy, fz = F
        # the force at p as a spatial force about the world origin: (F, p x F)
        return c, p, F, pin.Force(np.array((fx, fy, fz, py * fz - pz * fy, pz * fx - px * fz, px * fy - py * fx)))

    def _build_linear(self) -> None:
        """The affine part of the joint torques as one matrix product.

        y = L @ x + b gives [tau_link, tau_rotor]: tau_link = tau_J - f_v,link q',
        tau_rotor = tau_m - tau_J - f_v,motor theta', with tau_J = K (theta - q) + D (theta' - q').
        Only the smoothed Coulomb terms, end stops and contact forces remain per stage.
        """
        n, npos = self.n, self.npos
        L = np.zeros((2 * n, 2 * npos))
        for j in range(n):
            q, th, dq, dth = j, n + j, npos + j, npos + n + j
            for row, sign in ((j, 1.0), (n + j, -1.0)):
                L[row, q] -= sign * self.K[j]
                L[row, th] += sign * self.K[j]
                L[row, dq] -= sign * self.D[j]
                L[row, dth] += sign * self.D[j]
            L[j, dq] -= self.fv_link[j]
            L[n + j, dth] -= self.fv_motor[j]
        self._L = L
        self._b = np.zeros(2 * n)
        self._fc = np.concatenate([self.fc_link, self.fc_motor])
        self._has_coulomb = bool(np.any(self._fc))

    def _build_buffers(self) -> None:
        """Preallocated RK4 stage arrays and their views: a stage writes in place instead of building
        ~10 temporaries (each small numpy call costs ~0.4 us here, about its whole arithmetic)."""
        n, npos = self.n, self.npos
        size = 2 * npos
        self._K = np.empty((4, size))
        self._K_rows = list(self._K)
        self._k_parts = [(k[:npos], k[npos:npos + n], k[npos + n:npos + 2 * n], k[npos + 2 * n:]) for k in self._K]
        self._xs = xs = np.empty(size)  # the state a stage is evaluated at
        self._xs_parts = (xs[:n], xs[npos:npos + n], xs[npos:npos + 2 * n], xs[npos:])
        self._y = np.empty(2 * n)
        self._y_link, self._y_rotor = self._y[:n], self._y[n:]
        self._coulomb = np.empty(2 * n)
        self._w = np.empty(4)

    def derivative(self, t: float, x: np.ndarray) -> np.ndarray:
        """x' = [V, accelerations of q, theta and the body displacements] at (t, x), as a new array."""
        np.copyto(self._xs, x)
        self._stage(t, 0)
        return self._K[0].copy()

    def _stage(self, t: float, i: int) -> None:
        """x' at (t, self._xs) into stage row i."""
        n = self.n
        xs = self._xs
        q, dq, v, vel = self._xs_parts
        y = self._y
        np.dot(self._L, xs, out=y)
        y += self._b
        if self._has_coulomb:
            c = self._coulomb
            np.multiply(v, self._inv_vs, out=c)
            np.tanh(c, out=c)
            c *= self._fc
            y -= c
        tau_link = self._y_link
        if self._stops_near:
            tau_link = tau_link + self._stop_torque(q, dq)
        if self._joint_forces:
            tau_link = tau_link.copy()
            for fp in self._joint_forces:
                tau_link[fp.joint - 1] += fp.value(t)
        k_pos, k_link, k_rotor, k_body = self._k_parts[i]
        k_pos[:] = vel
        np.multiply(self._y_rotor, self._invB_free, out=k_rotor)
        if not (self._near or self._link_forces or self._bodies):
            k_link[:] = pin.aba(self.model, self.data, q, dq, tau_link)
            return
        forces, body_force = self._contact_forces(t, xs) if (self._near or self._link_forces) else ([], {})
        if forces:
            fext = self._fext
            for jid in self._fext_set:  # only the links that carried a force last time
                fext[jid] = self._zero_force
            per_link: dict[int, pin.Force] = {}
            for c, _, _, f in forces:
                jid = c.point.link
                per_link[jid] = per_link[jid] + f if jid in per_link else f
            oMi_all = self.kdata.oMi
            for jid, f in per_link.items():
                fext[jid] = oMi_all[jid].actInv(f)  # moved into the joint frame
            self._fext_set = list(per_link)
            k_link[:] = pin.aba(self.model, self.data, q, dq, tau_link, fext)
        else:
            k_link[:] = pin.aba(self.model, self.data, q, dq, tau_link)
        npos = self.npos
        for name, k, k_ret, d_ret, mass in self._body_consts:
            # the region is pushed along -normal by the contact force; a weak, critically damped
            # return spring (the person's posture) brings it back
            s_m, ds_m = float(xs[k]), float(xs[npos + k])
            k_body[k - 2 * n] = (-body_force.get(name, 0.0) - k_ret * s_m - d_ret * ds_m) / mass

    def _refresh_body_consts(self) -> None:
        """The body regions' constants for the coming stages (a property such as the critical damping
        costs a square root per call); taken again each tick, so a changed setting is seen."""
        self._body_consts = [(c.name, k, c.return_stiffness_N_m, c.return_damping_Ns_m, c.region.mass_kg)
                             for c, k in self._bodies]

    def _stop_torque(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """One-sided spring-damper end stops that never pull, on the joints near a stop this tick.

        Plain floats over those few joints: four numpy where/maximum calls on all joints cost
        ~12 us per RK4 stage, this ~1 us (the others are inside their range all tick, torque 0).
        """
        out = np.zeros(self.n)
        k, d = self.k_stop, self.d_stop
        for j in self._stops_near:
            qj, dqj = float(q[j]), float(dq[j])
            over = qj - self._q_max_l[j]
            if over > 0.0:
                out[j] = -max(0.0, k * over + d * dqj)
                continue
            under = qj - self._q_min_l[j]
            if under < 0.0:
                out[j] = max(0.0, -k * under - d * dqj)
        return out

    def _prepare_tick(self, dt_s: float) -> None:
        """Decide once per tick which contacts and end stops can act, so far ones cost nothing."""
        n, npos = self.n, self.npos
        q, dq = self.x[:n], self.x[npos:npos + n]
        if self.end_stops:
            # a stop can act within this tick if q is within 50 mrad of it: no joint moves 50 mrad in a
            # tick below 50 rad/s, far beyond any drive's speed
            self._stops_near = np.flatnonzero(np.abs(q - self._q_mid) > self._q_half).tolist()
        self._refresh_body_consts()
        if not self.contacts:
            self._near, self._near_consts = [], []
            return
        pin.forwardKinematics(self.model, self.kdata, q, dq)
        near = []
        for c in self.contacts:
            fid = c.point.frame_id
            p = pin.updateFramePlacement(self.model, self.kdata, fid).translation
            v = pin.getFrameVelocity(self.model, self.kdata, fid, LWA).linear
            k = self.body_index.get(c.name)
            s, ds = (self.x[k], self.x[npos + k]) if k is not None else (0.0, 0.0)
            margin = (float(np.linalg.norm(v)) + abs(ds)) * dt_s * 2.0 + 0.002
            if c.gap_m(p, s) < margin:
                near.append(c)
        self._near = near
        self._near_consts = [
            (c, c.point.frame_id, None if isinstance(c, SphereContact) else
             (*c.surface_m.tolist(), *c.normal.tolist()), c.stiffness_N_m, c.damping_Ns_m, self.body_index.get(c.name))
            for c in near]

    def step(self, dt_s: float, tau_m_Nm: np.ndarray | None = None, brake: np.ndarray | None = None,
             delay_s: float = 0.0) -> None:
        """Advance one control tick of dt_s; the motor torques are held (zero-order hold).

        New torques and brake states take effect `delay_s` into the tick (rounded up to a substep
        boundary): the bus and driver latency between the sensor sample and the command's effect.
        """
        npos = self.npos
        self._pending = None
        if tau_m_Nm is not None or brake is not None:
            if delay_s > 0.0:
                self._pending = (tau_m_Nm, brake, delay_s)
            else:
                self._apply_inputs(tau_m_Nm, brake)
        self._prepare_tick(dt_s)
        h = dt_s / self.substeps
        x, t, stage = self.x, self.t_s, self._stage
        xs, (k1, k2, k3, _) = self._xs, self._K_rows
        t_start = t
        if self.integrator == "rk4":
            w = self._w
            w[:] = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
            half = 0.5 * h
            for _ in range(self.substeps):
                x = self._switch_inputs_if_due(x, t - t_start)
                np.copyto(xs, x)
                stage(t, 0)
                np.multiply(k1, half, out=xs)
                xs += x
                stage(t + half, 1)
                np.multiply(k2, half, out=xs)
                xs += x
                stage(t + half, 2)
                np.multiply(k3, h, out=xs)
                xs += x
                stage(t + h, 3)
                x = x + w @ self._K  # x + h (k1 + 2 k2 + 2 k3 + k4) / 6 in one product
                t += h
        else:
            # semi-implicit (symplectic) Euler, first order: kept as the cheap reference
            # that the RK4 choice is measured against (docs/PLANT.md)
            for _ in range(self.substeps):
                x = self._switch_inputs_if_due(x, t - t_start)
                np.copyto(xs, x)
                stage(t, 0)
                v = x[npos:] + h * k1[npos:]
                x = np.concatenate((x[:npos] + h * v, v))
                t += h
        self.x = x
        if self._pending is not None:  # a delay of a whole tick or more: effective from the next tick
            self._apply_inputs(*self._pending[:2])
            self._pending = None
        self.t_s = self.t_s + dt_s
        self._update_truth()

    def effective_delay_s(self, dt_s: float, delay_s: float) -> float:
        """When into a tick of dt_s inputs given with delay_s take effect: the first substep boundary at or
        after it (dt_s: the next tick)."""
        if delay_s <= 0.0:
            return 0.0
        h = dt_s / self.substeps
        return min(dt_s, math.ceil(delay_s / h - 1e-12 / h) * h)

    def _switch_inputs_if_due(self, x: np.ndarray, elapsed_s: float) -> np.ndarray:
        """At the first substep boundary at or after the command delay, the new inputs take effect."""
        if self._pending is not None and elapsed_s >= self._pending[2] - 1e-12:
            self.x = x
            self._apply_inputs(*self._pending[:2])
            self._pending = None
            return self.x
        return x

    def _apply_inputs(self, tau_m_Nm, brake) -> None:
        n, npos = self.n, self.npos
        if tau_m_Nm is not None:
            self.tau_m_Nm = np.asarray(tau_m_Nm, float)
            self._b[n:] = self.tau_m_Nm
        if brake is not None:
            free = 1.0 - np.asarray(brake, float)
            self.x[npos + n:npos + 2 * n] *= free  # an engaging brake stops the rotor
            self.free = free
            self._invB_free = free / self.B

    # ---- ground truth
    def _update_truth(self) -> None:
        n = self.n
        tau_ext = np.zeros(n)
        forces = []
        if self._near or self._link_forces:
            forces, _ = self._contact_forces(self.t_s, self.x)
        active = {id(c): (p, np.array(F)) for c, p, F, _ in forces}
        for c in self.contacts + self.forces:
            tr = self.truth[c.name]
            if c in self.forces and c.joint:
                F = np.zeros(3)
                mag = abs(c.value(self.t_s))
                tau_ext[c.joint - 1] += c.value(self.t_s)
            elif id(c) in active:
                p, F = active[id(c)]
                tau_ext += self.joint_torques_of_force(c.point.link, p, F)
                mag = float(np.linalg.norm(F))
            else:
                F, mag = np.zeros(3), 0.0
            tr.force_N = F
            was = tr.in_contact
            tr.in_contact = mag > 1e-9
            if tr.in_contact and not was and tr.onset_s is None:
                tr.onset_s = self.t_s
            if was and not tr.in_contact:
                tr.release_s = self.t_s
            tr.peak_force_N = max(tr.peak_force_N, mag)
        self.tau_ext_Nm = tau_ext

    def joint_torques_of_force(self, link: int, p_world: np.ndarray, F_world: np.ndarray) -> np.ndarray:
        """J_p^T F from the joint axes: tau_j = z_j . ((p - o_j) x F) for each joint j moving the point.

        Written from the geometry (not pin's Jacobian) so tests can check it against
        pin.computeFrameJacobian independently. Uses self.kdata's kinematics.
        """
        tau = [0.0] * self.n
        px, py, pz = p_world.tolist()
        fx, fy, fz = F_world.tolist()
        oMi_all, parents = self.kdata.oMi, self._parents
        j = link
        while j > 0:  # in plain floats: a 3-vector numpy op costs more than its arithmetic
            oMi = oMi_all[j]
            zx, zy, zz = oMi.rotation[:, 2].tolist()
            ox, oy, oz = oMi.translation.tolist()
            rx, ry, rz = px - ox, py - oy, pz - oz
            tau[j - 1] = zx * (ry * fz - rz * fy) + zy * (rz * fx - rx * fz) + zz * (rx * fy - ry * fx)
            j = parents[j]
        return np.array(tau)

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
