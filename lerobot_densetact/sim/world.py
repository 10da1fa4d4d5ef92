"""The simulated gripper: four current-controlled XL330 joints, two DenseTact gels and the sheet stack.

Mechanics, stepped at ``physics_hz`` (1 kHz by default):

* each joint is a rigid body (motor rotor inertia reflected through the gearbox) driven by the motor's
  position PID in current units, saturated at the current limit, times the torque constant;
* the two fingers are planar two-link chains (the right one the mirror image of the left one) ending in
  hemispherical gels; their normal contact is Hertzian (two spheres) in series with the compression of the
  layers, so the contact radius grows with the normal force;
* tangentially the contact is the series chain gel | layer 1 | ... | layer n | gel. The massless sheets carry
  one shear force F. The elastic part of the chain (each gel's whole-dome shear and bending, each layer's
  shear, and each gel's local Mindlin compliance, which grows as F approaches the strength of the
  interface that gel touches: partial slip, with the contact area shrinking under shear) stores the relative
  drive motion
  that the interfaces do not slip. Every interface slips at its own rate-and-state rate
  v_i(F) = 2 V* exp(-psi_i / a_i) sinh(F / (a_i N)), with its own aging state theta_i, so the sliding is
  shared among the interfaces by their own laws and a middle sheet can be dragged partway. Each tick solves
  the one scalar equation x_elastic(F) + dt sum_i v_i(F) = x_elastic(F_before) + dt v_drive for F by Newton
  (implicit: stable however fast a slip). No stick/slip switch: stick-slip is the contact aged under the grasp
  (the state effect b) breaking away above the level at which it then slides, released through the joints'
  inertia and the chain's stiffness; velocity weakening (b > a, sheet on sheet) makes the slip localise on
  the weakest such interface, rate strengthening (the gel contacts) makes interfaces share it;
* the sheets resist a tilt of the contact plane with their bending stiffness (paper; silk's is negligible).

The chain is quasi-static (massless: the sheets weigh grams against stiffnesses of kN/m, so they settle
within a tick); the joints are dynamic. The hot loop is plain Python on floats: for four joints it is
faster than numpy on tiny arrays.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from lerobot_densetact.constants import OPEN_POSE_RAD
from lerobot_densetact.kinematics import GEOMETRY

from .checks import check_layers, check_material, check_positive, check_resolution
from .contact_table import ROWS, ContactTable
from .materials import (
    AREA_LOSS_AT_SLIP,
    GEL,
    MOTOR,
    REFERENCE_SPEED,
    SLIDE_SPEED,
    SLIP_EVENT_DROP_RATE,
    Material,
    RecordingSession,
    Stack,
    TrialParams,
    drift_params,
    sample_params,
)
from .motor import (
    MODE_CURRENT,
    MODE_CURRENT_POSITION,
    MODE_EXTENDED_POSITION,
    MODE_POSITION,
    RAD_PER_TICK,
    SimMotor,
)
from .render import SensorRenderer

SIDES: tuple[str, str] = ("left", "right")

_RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


class World:
    """The gripper, its gels and a stack of ``layers`` sheets of ``material``; see the module docstring.

    At construction the gripper is assembled with torque off, resting in the open pose
    [-0.9, 1.8, 0.9, -1.8] rad, the control tables at factory values and the stack between the (not
    touching) fingertips. ``seed`` draws the trial's physical variation (:func:`sample_params`),
    ``recording_session`` what it shares with the other trials of its recording session
    (:func:`sample_recording_session`; None: a session of its own), and ``session_position`` moves it by the
    session's slow drift (:func:`drift_params`: -0.5 at the session's first trial, +0.5 at its last, times
    the drift's scale; 0, no drift, by default).
    """

    def __init__(
        self,
        material: str | Material = "cloth",
        layers: int = 1,
        seed: int = 0,
        width: int = 1024,
        height: int = 768,
        physics_hz: float = 1000.0,
        *,
        compression: str = "fast",
        session_position: float = 0.0,
        recording_session: RecordingSession | None = None,
    ) -> None:
        mat = check_material(material)
        check_layers(layers)
        check_resolution(width, height)
        check_positive("physics_hz", physics_hz, 1000.0)
        self.material = mat
        self.seed = int(seed)
        self.width, self.height = int(width), int(height)
        self.physics_hz = float(physics_hz)
        self.dt = 1.0 / self.physics_hz
        self.params: TrialParams = drift_params(sample_params(self.seed, recording_session), session_position)
        self.stack = Stack(self.material, int(layers), self.params)
        self.motors: tuple[SimMotor, SimMotor, SimMotor, SimMotor] = tuple(
            SimMotor(i + 1, a) for i, a in enumerate(OPEN_POSE_RAD)
        )  # type: ignore[assignment]
        self._ticks = 0
        self._requested_s = 0.0
        # Contact state.
        self._elastic_m = 0.0  # tangential elastic displacement stored in the chain
        # each gel's (left, right) shear over the strength of the interface it touches, at the last tick
        self._r_prev = (0.0, 0.0)
        # each gel's local displacement over its linear value (partial slip, area loss), for the renderer
        self._mindlin_gain = (1.0, 1.0)
        self._tilt0: tuple[float, float] | None = None  # the contact normal when the stack was gripped
        self._slip_speed = 0.0
        self._in_slip_event = False
        self.slide_time_s = 0.0  # time during which the interfaces slid (summed rate > SLIDE_SPEED)
        self._shear_n = 0.0  # common shear force of the chain (on the right gel, along the tangent)
        self._normal_n = 0.0
        self._overlap_m = 0.0
        self.slip_events = 0
        e_l = GEL.youngs_pa * self.params.gel_modulus_scale[0]
        e_r = GEL.youngs_pa * self.params.gel_modulus_scale[1]
        self._gel_e = (e_l, e_r)
        self._gel_g = tuple(e / (2.0 * (1.0 + GEL.poisson)) for e in self._gel_e)
        self._contact = ContactTable(self.stack, self._gel_e, self._gel_g)
        self._thinner: tuple[Stack, ContactTable] | None = None  # prepare_removal's
        self._kin = self._kinematics()
        self._estimator_rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(0xF0,)))
        self._renderers: dict[str, SensorRenderer] = {}
        self._compression = compression
        SensorRenderer.check_compression(compression)

    # ------------------------------------------------------------------ public API
    @property
    def time_s(self) -> float:
        return self._ticks / self.physics_hz

    @property
    def layers(self) -> int:
        return self.stack.layers

    @property
    def joint_angles(self) -> np.ndarray:
        """True joint angles (rad), motors 1..4."""
        return np.array([m.angle_rad for m in self.motors])

    @property
    def normal_force(self) -> float:
        return self._normal_n

    @property
    def shear_force(self) -> float:
        """The force the chain transmits tangentially (N, signed)."""
        return self._shear_n

    @property
    def partial_slip_gain(self) -> tuple[float, float]:
        """Each gel's (left, right) local displacement over its linear value at the last tick: Mindlin's
        partial slip under the friction of the interface that gel touches, and the contact area's loss under
        shear. The renderer draws the gels' local shear with it."""
        return self._mindlin_gain

    @property
    def slip_speed(self) -> float:
        """Summed slip rate of all interfaces at the last tick (m/s): the drive motion the chain does not
        store elastically."""
        return self._slip_speed

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds in whole physics ticks; the remainder carries to the next call."""
        if not math.isfinite(dt_s) or dt_s < 0:
            raise ValueError(f"dt_s must be a finite number >= 0, got {dt_s!r}")
        self._requested_s += dt_s
        target = int(math.floor(self._requested_s * self.physics_hz + 1e-6))
        n = target - self._ticks
        if n > 0:
            self._run(n)

    def prepare_removal(self) -> None:
        """Tabulate the stack one sheet thinner ahead of :meth:`remove_layer`, which then takes no time. A
        wall-clock session calls this before the trial: tabulating takes about 20 ms under the session's
        lock, which would hold up the cameras' frames at the very instant the detector must judge them, as
        a sheet pulled out of a real gripper does not."""
        if self.stack.layers == 0:
            raise ValueError("there is no layer left to remove (layers is 0)")
        thinner = copy.deepcopy(self.stack)
        thinner.layers -= 1
        thinner.rebuild()
        self._thinner = (thinner, ContactTable(thinner, self._gel_e, self._gel_g))

    def remove_layer(self) -> None:
        """Pull one sheet out of the stack now; the remaining chain re-forms unloaded in shear."""
        if self._thinner is None:
            self.prepare_removal()
        self.stack, self._contact = self._thinner
        self._thinner = None
        self._elastic_m = 0.0
        self._shear_n = 0.0

    def wrench(self, side: str) -> np.ndarray:
        """True wrench (6,) [fx, fy, fz, tx, ty, tz] the fingertip applies to the stack, in its sensor frame.

        Sensor frame: x along the dome's axis, out of the sensor (fx >= 0 when pressing); y in the finger's
        plane; z = x cross y (out of the plane, the joints' axis). Moments about the dome's centre, N m.
        """
        i = self._side_index(side)
        k = self._kin
        f = k["f"][i]  # force on this finger from the contact (world, planar)
        d, ey = k["d"][i], k["ey"][i]
        fx = -(f[0] * d[0] + f[1] * d[1])
        fy = -(f[0] * ey[0] + f[1] * ey[1])
        r = k["r"][i]  # contact point relative to the dome centre (world, planar)
        rx = r[0] * d[0] + r[1] * d[1]
        ry = r[0] * ey[0] + r[1] * ey[1]
        rz = self.params.placement_m[i]
        # moment r x F with F = (fx, fy, 0)
        return np.array([fx, fy, 0.0, -rz * fy, rz * fx, rx * fy - ry * fx], dtype=np.float64)

    def estimated_wrench(self) -> np.ndarray:
        """The calibrated (left) sensor's wrench as its image-to-wrench network reports it: the true wrench
        through the trial's per-axis gain, offset and noise (:func:`sample_params`). This, not the true
        wrench, is what the force stop and the recorded ``tactile_left.*`` features see; each call is one
        estimate, with fresh noise."""
        p = self.params
        noise = self._estimator_rng.normal(0.0, 1.0, 6) * np.asarray(p.wrench_noise)
        return self.wrench("left") * np.asarray(p.wrench_gain) + np.asarray(p.wrench_bias) + noise

    def contact_state(self, side: str) -> dict:
        """What the renderer needs about one gel: force, spot size, indentation, spot position, shear."""
        i = self._side_index(side)
        k = self._kin
        row = self._contact.lookup(self._overlap_m)
        n_force, a, dg, _c, cl_l, cd_l, cl_r, cd_r = row
        share = (1.0 / self._gel_e[i]) / (1.0 / self._gel_e[0] + 1.0 / self._gel_e[1])
        d, ey, nrm = k["d"][i], k["ey"][i], k["n_out"][i]
        theta = math.atan2(nrm[0] * ey[0] + nrm[1] * ey[1], nrm[0] * d[0] + nrm[1] * d[1])
        f = k["f"][i]
        t = k["t"]
        f_t = f[0] * t[0] + f[1] * t[1]
        along = t[0] * ey[0] + t[1] * ey[1]
        c_loc, c_dome = (cl_l, cd_l) if i == 0 else (cl_r, cd_r)
        c_loc *= self.partial_slip_gain[i]
        return {
            "normal_n": n_force if self._overlap_m > 0 else 0.0,
            "radius_m": a if self._overlap_m > 0 else 0.0,
            "indent_m": dg * share if self._overlap_m > 0 else 0.0,
            "theta_rad": theta,
            "offset_m": self.params.placement_m[i],
            "shear_local_m": f_t * along * c_loc if self._overlap_m > 0 else 0.0,
            "shear_dome_m": f_t * along * c_dome if self._overlap_m > 0 else 0.0,
        }

    def render(self, side: str) -> np.ndarray:
        """(height, width, 3) uint8 RGB image of one fingertip's camera in the current state."""
        return self.renderer(side).render(self.contact_state(side))

    def renderer(self, side: str) -> SensorRenderer:
        """The camera of one fingertip. ``renderer(side).render(contact_state(side))`` is :meth:`render`
        in two halves, so that a caller can take the state under a lock and render outside it."""
        r = self._renderers.get(side)
        if r is None:
            i = self._side_index(side)
            r = SensorRenderer(side, self.width, self.height, self.params, i, compression=self._compression)
            self._renderers[side] = r
        return r

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _side_index(side: str) -> int:
        if side == "left":
            return 0
        if side == "right":
            return 1
        raise ValueError(f"side must be one of {list(SIDES)}, got {side!r}")

    def _kinematics(self) -> dict:
        """Geometry of the current pose and the contact forces (for wrench/render; not the hot loop)."""
        q = [m.angle_rad for m in self.motors]
        g = GEOMETRY
        rr = GEL.radius_m
        out: dict = {"d": [], "ey": [], "r": [], "f": [], "n_out": []}
        centres, o2s, dirs = [], [], []
        for side, (a1, a2) in enumerate(((q[0], q[1]), (-q[2], -q[3]))):
            # finger frame: x towards the other finger; the left finger's frame is the world's, the right
            # one's is mirrored (x -> -x) with its angles negated
            o2 = (-g.half_base_m + g.proximal_m * math.sin(a1), g.proximal_m * math.cos(a1))
            b2 = a1 + a2
            dvec = (math.sin(b2), math.cos(b2))
            cen = (o2[0] + (g.distal_m - rr) * dvec[0], o2[1] + (g.distal_m - rr) * dvec[1])
            if side == 1:
                o2 = (-o2[0], o2[1])
                dvec = (-dvec[0], dvec[1])
                cen = (-cen[0], cen[1])
            centres.append(cen)
            o2s.append(o2)
            dirs.append(dvec)
        dx, dy = centres[1][0] - centres[0][0], centres[1][1] - centres[0][1]
        dist = math.hypot(dx, dy)
        n = (dx / dist, dy / dist)
        t = (-n[1], n[0])
        nf, f_sh = self._normal_n, self._shear_n
        forces = [
            (-nf * n[0] - f_sh * t[0], -nf * n[1] - f_sh * t[1]),
            (nf * n[0] + f_sh * t[0], nf * n[1] + f_sh * t[1]),
        ]
        for i in range(2):
            d = dirs[i]
            out["d"].append(d)
            out["ey"].append((-d[1], d[0]))
            sgn = 1.0 if i == 0 else -1.0
            nrm = (sgn * n[0], sgn * n[1])  # from this dome's centre towards the contact
            out["n_out"].append(nrm)
            out["r"].append((nrm[0] * rr, nrm[1] * rr))
            out["f"].append(forces[i])
        out["t"] = t
        return out

    def _run(self, n_ticks: int) -> None:
        """The hot loop: ``n_ticks`` physics ticks."""
        dt = self.dt
        g = GEOMETRY
        b = g.half_base_m
        l1 = g.proximal_m
        rr = GEL.radius_m
        l2c = g.distal_m - rr
        contact = self._contact
        two_r_h = 2.0 * rr + contact.thickness_m
        kt = MOTOR.torque_constant_nm_per_a / 1000.0  # N m per mA
        visc, coul, v0 = MOTOR.viscous_nm_s, MOTOR.coulomb_nm, MOTOR.coulomb_vel
        inertia = (MOTOR.inertia_proximal, MOTOR.inertia_distal, MOTOR.inertia_proximal, MOTOR.inertia_distal)
        motors = self.motors
        tab_n, tab_crest, tab_cm = contact.normal_n, contact.linear_compliance, contact.local_compliance
        d_step, d_max, i_last = contact.overlap_step_m, contact.max_overlap_m, ROWS - 2
        bending = contact.bending_nm_per_rad
        # interfaces as flat lists (the loop is scalar Python)
        ifs = self.stack.interfaces
        n_if = len(ifs)
        rng_if = range(n_if)
        mu0 = [f.friction.mu0 for f in ifs]
        bb = [f.friction.b for f in ifs]
        inv_a = [1.0 / f.friction.a for f in ifs]
        dc = [f.friction.dc_m for f in ifs]
        v_dc = [REFERENCE_SPEED / d for d in dc]
        theta = [f.theta_s for f in ifs]
        slipped = [f.slip_m for f in ifs]
        theta_fresh = [d / REFERENCE_SPEED for d in dc]
        # Each gel's partial slip follows the friction of the interface it touches (the first for the left
        # gel, the last for the right; one gel-gel interface without layers): the sheets are 40-1600 times
        # stiffer in plane than the gel at the contact's scale, so no annulus opens between two of them
        # (docs/simulator.md). Each gel's share of the local compliance is fixed by the moduli: 1/G.
        last_if = n_if - 1
        w_loc_l = (1.0 / self._gel_g[0]) / (1.0 / self._gel_g[0] + 1.0 / self._gel_g[1])
        w_loc_r = 1.0 - w_loc_l
        a_min = min(f.friction.a for f in ifs)
        a_max = max(f.friction.a for f in ifs)
        psi = [0.0] * n_if
        vel = [0.0] * n_if
        vstar = REFERENCE_SPEED
        area_loss = AREA_LOSS_AT_SLIP
        slide_speed, drop_rate = SLIDE_SPEED, SLIP_EVENT_DROP_RATE
        elastic = self._elastic_m
        f_sh = self._shear_n
        abs_prev = abs(f_sh)
        tilt0 = self._tilt0
        in_event = self._in_slip_event
        slide_time = 0.0
        r_prev_l, r_prev_r = self._r_prev
        sin, cos, sqrt, tanh, exp, log, atan2 = (
            math.sin,
            math.cos,
            math.sqrt,
            math.tanh,
            math.exp,
            math.log,
            math.atan2,
        )
        inv_tick = 1.0 / RAD_PER_TICK
        q = [m.angle_rad for m in motors]
        qd = [m.velocity_rad_s for m in motors]
        integ = [m.integral_ma for m in motors]
        cur = [0.0, 0.0, 0.0, 0.0]
        nf = overlap = vs_abs = 0.0
        slips = 0
        tau_c = [0.0, 0.0, 0.0, 0.0]
        for _ in range(n_ticks):
            # ---- kinematics (left in world frame, right in its mirrored frame)
            a1, a2 = q[0], q[1]
            m1, m2 = -q[2], -q[3]
            s1, c1 = sin(a1), cos(a1)
            s2, c2 = sin(a1 + a2), cos(a1 + a2)
            o2lx, o2ly = -b + l1 * s1, l1 * c1
            clx, cly = o2lx + l2c * s2, o2ly + l2c * c2
            t1, u1 = sin(m1), cos(m1)
            t2, u2 = sin(m1 + m2), cos(m1 + m2)
            o2rx_m, o2ry = -b + l1 * t1, l1 * u1
            crx_m, cry = o2rx_m + l2c * t2, o2ry + l2c * u2
            crx = -crx_m
            dx, dy = crx - clx, cry - cly
            dist = sqrt(dx * dx + dy * dy)
            nx, ny = dx / dist, dy / dist
            overlap = two_r_h - dist
            if overlap > 0.0:
                x = (overlap if overlap < d_max else d_max) / d_step
                i = int(x)
                if i > i_last:
                    i = i_last
                w = x - i
                nf = tab_n[i] + w * (tab_n[i + 1] - tab_n[i])
                crest = tab_crest[i] + w * (tab_crest[i + 1] - tab_crest[i])
                cm = tab_cm[i] + w * (tab_cm[i + 1] - tab_cm[i])
                # contact points (material points of each gel at the contact)
                plx, ply = clx + nx * rr, cly + ny * rr
                prx, pry = crx - nx * rr, cry - ny * rr
                # material velocity of the left contact point: qd1 rot(P-O1) + qd2 rot(P-O2), rot(x,y)=(y,-x)
                vlx = qd[0] * ply + qd[1] * (ply - o2ly)
                vly = -qd[0] * (plx + b) - qd[1] * (plx - o2lx)
                # right: mirrored frame, angles m = -q
                pmx = -prx
                vmx = -qd[2] * pry - qd[3] * (pry - o2ry)
                vmy = qd[2] * (pmx + b) + qd[3] * (pmx - o2rx_m)
                vrx, vry = -vmx, vmy
                tx, ty = -ny, nx
                v_rel = (vlx - vrx) * tx + (vly - vry) * ty
                # ---- friction chain: strengths from the states, then F by Newton on the implicit step
                for k in rng_if:
                    psi[k] = mu0[k] + bb[k] * log(theta[k] * v_dc[k])
                psi_w = min(psi)  # the chain as a whole carries no more than its weakest interface
                mun_l = psi[0] * nf  # where each gel's slip annulus opens: the interface it touches
                mun_r = psi[last_if] * nf
                # each gel's contact area shrinks under its shear
                cm_l = w_loc_l * cm / sqrt(1.0 - area_loss * r_prev_l * r_prev_l)
                cm_r = w_loc_r * cm / sqrt(1.0 - area_loss * r_prev_r * r_prev_r)
                cm_lin = cm_l + cm_r
                cm15_l = 1.5 * cm_l * mun_l
                cm15_r = 1.5 * cm_r * mun_r
                inv_n = 1.0 / nf
                x_target = elastic + v_rel * dt
                # F is the root of x_elastic(F) + dt sum_i v_i(F) = x_target: both terms are odd and increasing,
                # so F has the sign of x_target and solves P(f) = X for f = |F|, X = |x_target|, with
                # P(f) <= X bounding f by X over the linear compliance (a bracket). Newton runs on
                # ln P - ln X, which the exponential slip rates make nearly linear where they dominate (one
                # step per e-fold otherwise), with bisection as the fallback inside the bracket. Start from the
                # last shear, or from what the weakest interface can hold now if the normal force fell below it.
                sx = 1.0 if x_target >= 0.0 else -1.0
                big_x = x_target * sx
                lo, hi = 0.0, big_x / (crest + cm_lin)
                f_cap = nf * (psi_w + 3.0 * a_max)
                f = f_sh * sx
                f = f if 0.0 < f < f_cap else min(f_cap, 0.5 * hi)
                f = hi if f > hi else f
                tol = 1e-4 * a_min * nf  # a ten-thousandth of an e-fold of the slip rates
                vs = 0.0
                r_l = r_r = 0.0
                if big_x > 0.0:
                    log_x = log(big_x)
                    for _it in range(60):
                        p_el = crest * f
                        dp = crest
                        r_l = f / mun_l
                        if r_l < 0.999:
                            q13 = (1.0 - r_l) ** (1.0 / 3.0)
                            p_el += cm15_l * (1.0 - q13 * q13)
                            dp += cm_l / q13
                        else:  # beyond the annulus' limit the local compliance stays at its last slope
                            p_el += cm15_l * 0.99 + 10.0 * cm_l * (f - 0.999 * mun_l)
                            dp += 10.0 * cm_l
                        r_r = f / mun_r
                        if r_r < 0.999:
                            q13 = (1.0 - r_r) ** (1.0 / 3.0)
                            p_el += cm15_r * (1.0 - q13 * q13)
                            dp += cm_r / q13
                        else:
                            p_el += cm15_r * 0.99 + 10.0 * cm_r * (f - 0.999 * mun_r)
                            dp += 10.0 * cm_r
                        vs = 0.0
                        for k in rng_if:
                            zk = (f * inv_n - psi[k]) * inv_a[k]
                            if zk > -25.0:
                                if zk > 600.0:
                                    zk = 600.0
                                e2 = exp(zk - 2.0 * f * inv_n * inv_a[k])
                                e1 = exp(zk)
                                vk = vstar * (e1 - e2)
                                vs += vk
                                dp += dt * vstar * (e1 + e2) * inv_n * inv_a[k]
                                vel[k] = vk * sx
                            else:
                                vel[k] = 0.0
                        p_tot = p_el + dt * vs
                        g = log(p_tot) - log_x if p_tot > 0.0 else -1.0
                        if g > 0.0:
                            hi = f
                        else:
                            lo = f
                        nxt = f - g * p_tot / dp if p_tot > 0.0 else 0.5 * (lo + hi)
                        if not lo < nxt < hi:
                            nxt = 0.5 * (lo + hi)
                        if -tol < nxt - f < tol or -1e-12 < g < 1e-12:
                            f = nxt
                            break
                        f = nxt
                else:
                    f = 0.0
                    for k in rng_if:
                        vel[k] = 0.0
                F = f * sx
                vs *= sx
                f_sh = F
                elastic = x_target - dt * vs
                r_prev_l = r_l if 0.0 < r_l < 1.0 else (1.0 if r_l >= 1.0 else 0.0)
                r_prev_r = r_r if 0.0 < r_r < 1.0 else (1.0 if r_r >= 1.0 else 0.0)
                vs_abs = 0.0
                for k in rng_if:
                    v = vel[k]
                    av = v if v >= 0.0 else -v
                    vs_abs += av
                    slipped[k] += v * dt
                    xk = av * dt / dc[k]
                    if xk < 1e-9:
                        theta[k] += dt
                    else:  # the aging law's exact step at constant slip rate
                        ex = exp(-xk)
                        theta[k] = dc[k] / av * (1.0 - ex) + theta[k] * ex
                if vs_abs > slide_speed:
                    slide_time += dt
                # a dynamic slip: the shear collapses faster than any drive reversal unloads it (hysteresis:
                # the event lasts until the shear stops falling)
                fall = (abs_prev - (f_sh if f_sh >= 0.0 else -f_sh)) / dt
                abs_prev = f_sh if f_sh >= 0.0 else -f_sh
                if in_event:
                    in_event = fall > 0.0
                elif fall > drop_rate:
                    in_event = True
                    slips += 1
                # forces on the left finger: -N n - F t ; on the right: +N n + F t
                flx, fly = -nf * nx - f_sh * tx, -nf * ny - f_sh * ty
                tau_c[0] = flx * ply - fly * (plx + b)
                tau_c[1] = flx * (ply - o2ly) - fly * (plx - o2lx)
                fmx, fmy = -(nf * nx + f_sh * tx), nf * ny + f_sh * ty
                tau_c[2] = -(fmx * pry - fmy * (pmx + b))
                tau_c[3] = -(fmx * (pry - o2ry) - fmy * (pmx - o2rx_m))
                if bending > 0.0:
                    # the sheets resist a tilt of the contact plane: a couple -k (tilt) shared by the fingers,
                    # which enters every joint as -couple (see the torques above)
                    if tilt0 is None:
                        tilt0 = (nx, ny)
                    tilt = atan2(tilt0[0] * ny - tilt0[1] * nx, tilt0[0] * nx + tilt0[1] * ny)
                    couple = 0.5 * bending * tilt
                    tau_c[0] += couple
                    tau_c[1] += couple
                    tau_c[2] += couple
                    tau_c[3] += couple
            else:
                nf = f_sh = 0.0
                elastic = 0.0
                r_prev_l = r_prev_r = 0.0
                vs_abs = 0.0
                in_event = False
                tilt0 = None
                for k in rng_if:  # the stack is released: its contacts start afresh at the next grip
                    theta[k] = theta_fresh[k]
                    vel[k] = 0.0
                tau_c[0] = tau_c[1] = tau_c[2] = tau_c[3] = 0.0
            # ---- motors and joint dynamics
            for j in range(4):
                m = motors[j]
                tau = tau_c[j]
                if m.torque_enabled:
                    mode = m.operating_mode
                    if mode in (MODE_CURRENT_POSITION, MODE_POSITION, MODE_EXTENDED_POSITION):
                        present = int(round(q[j] * inv_tick))  # ticks relative to 2048
                        err = (m.goal_position - 2048) - present
                        integ[j] += m.position_i_gain / 65536.0 * err
                        i_cmd = (
                            m.position_p_gain / 128.0 * err
                            + integ[j]
                            - m.position_d_gain / 16.0 * qd[j] * _RPM_PER_RAD_S
                        )
                        lim_ma = m.current_limit
                        if mode == MODE_CURRENT_POSITION and m.goal_current < lim_ma:
                            lim_ma = m.goal_current
                        lim_ma = abs(lim_ma)
                    elif mode == MODE_CURRENT:
                        i_cmd = float(m.goal_current)
                        lim_ma = abs(m.current_limit)
                    else:
                        i_cmd = 0.0
                        lim_ma = 0.0
                    if i_cmd > lim_ma:
                        i_cmd = lim_ma
                    elif i_cmd < -lim_ma:
                        i_cmd = -lim_ma
                    tau += kt * i_cmd
                else:
                    i_cmd = 0.0
                    integ[j] = 0.0
                cur[j] = i_cmd
                v = qd[j]
                tau -= visc * v + coul * tanh(v / v0)
                v += tau / inertia[j] * dt
                qd[j] = v
                q[j] += v * dt
        for j, m in enumerate(motors):
            m.angle_rad = q[j]
            m.velocity_rad_s = qd[j]
            m.integral_ma = integ[j]
            m.current_ma = cur[j]
        for k, f in enumerate(ifs):
            f.theta_s = theta[k]
            f.slip_m = slipped[k]
        gains = [1.0, 1.0]
        if nf > 0.0 and f_sh != 0.0:
            # each gel's local displacement over its linear value, for the renderer (once per call)
            for side, k in enumerate((0, n_if - 1)):
                r = min(abs(f_sh) / (max(psi[k], 1e-6) * nf), 0.999)
                gains[side] = (
                    1.5 / r * (1.0 - (1.0 - r) ** (2.0 / 3.0)) / math.sqrt(1.0 - AREA_LOSS_AT_SLIP * r * r)
                )
        self._mindlin_gain = (gains[0], gains[1])
        self._elastic_m = elastic
        self._shear_n = f_sh
        self._normal_n = nf
        self._overlap_m = overlap
        self._slip_speed = vs_abs
        self._r_prev = (r_prev_l, r_prev_r)
        self._in_slip_event = in_event
        self._tilt0 = tilt0
        self.slide_time_s += slide_time
        self.slip_events += slips
        self._ticks += n_ticks
        self._kin = self._kinematics()
