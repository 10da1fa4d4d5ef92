"""Materials, the gel, and the per-trial variation of the simulated world.

Every number here is either a measured/published figure or a stated piece of physical reasoning; the
comment next to it says which. Nothing in this module (or anywhere in :mod:`lerobot_densetact.sim`) lets
the layer count reach the outputs except through the physical stack it builds: its thickness, its normal
and shear compliance and the friction at each of its interfaces.

Units are SI throughout (m, N, Pa, s) unless a name says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MAX_LAYERS = 5  # the paper's classes are 0..3; 4 and 5 are its "future work" and are supported here


@dataclass(frozen=True)
class Material:
    """One thin sheet material, per layer."""

    name: str
    thickness_m: float  # uncompressed thickness of one layer
    compress_max: float  # fraction of the thickness lost under very high pressure (fibre packing limit)
    compress_p50_pa: float  # pressure at which half of ``compress_max`` is reached (van Wyk-like law)
    shear_modulus_pa: float  # effective through-thickness shear modulus of one layer
    mu_s_gel: float  # static friction, silicone gel on this material
    mu_k_gel: float  # kinetic friction, gel on this material
    mu_s_self: float  # static friction, this material on itself
    mu_k_self: float  # kinetic friction, material on material

    def compression(self, pressure_pa: float) -> float:
        """Thickness (m) one layer loses at a mean contact pressure ``pressure_pa``."""
        p = max(pressure_pa, 0.0)
        return self.thickness_m * self.compress_max * p / (p + self.compress_p50_pa)


MATERIALS: dict[str, Material] = {
    # Thin silk (habotai-like plain weave). 0.16 mm a layer is the paper's figure. Woven fabric is very
    # compressible at low pressure (Kawabata KES-FB3 compression tests of light silks lose 20-40 % of their
    # thickness by 50 kPa); we take 35 % at most with half of it by 20 kPa. Through-thickness shear of a
    # thin weave is soft but, over a 4 mm contact, still ~50x stiffer than the gel (0.2 MPa). Silicone gel
    # on fabric: mu ~ 0.5-1.0 (lower on smooth filament weaves such as silk, whose surface is nearly flat);
    # we take 0.70. Silk on silk is one of the most slippery fabric pairs (fabric-on-fabric friction of
    # silk ~ 0.2-0.3, kinetic ~ 20 % below static).
    "cloth": Material(
        name="cloth",
        thickness_m=0.16e-3,
        compress_max=0.35,
        compress_p50_pa=20e3,
        shear_modulus_pa=0.2e6,
        mu_s_gel=0.70,
        mu_k_gel=0.56,
        mu_s_self=0.26,
        mu_k_self=0.20,
    ),
    # 80 g/m^2 printer paper: 0.10 mm (typical caliper 100-110 um). Paper is dense: a few % compression at
    # tens of kPa (we take 10 % at most, half by 50 kPa). Through-thickness shear modulus of paper is of the
    # order of 10-100 MPa, i.e. rigid next to the gel. Silicone on paper: mu ~ 0.5-0.9 (0.65). Paper on paper:
    # static 0.4-0.6, kinetic 0.3-0.4 (the classic inclined-plane figures for copy paper). Paper on paper is
    # thus much closer to gel on paper than silk on silk is to gel on silk: the shear contrast between one
    # and two layers is smaller for paper, which is why paper is harder to tell apart.
    "paper": Material(
        name="paper",
        thickness_m=0.10e-3,
        compress_max=0.10,
        compress_p50_pa=50e3,
        shear_modulus_pa=20e6,
        mu_s_gel=0.65,
        mu_k_gel=0.52,
        mu_s_self=0.45,
        mu_k_self=0.35,
    ),
}

# Gel on gel (0 layers): soft platinum silicone on itself is tacky, mu well above 1 (1.5-3 reported for
# soft elastomer pairs); we take 2.0 static, 1.5 kinetic. It is the highest of all the pairs, as DESIGN.md asks.
MU_S_GEL_GEL = 2.0
MU_K_GEL_GEL = 1.5


@dataclass(frozen=True)
class GelSpec:
    """The DenseTact 2.0 hemispherical gel (nominal values; each trial scales the modulus)."""

    radius_m: float = 15e-3  # dome radius: the DenseTact 2.0 dome is about 30 mm across
    youngs_pa: float = 0.15e6  # soft platinum silicone of Shore 00-30..00-50 class: E ~ 0.1-0.3 MPa
    poisson: float = 0.49  # silicone is nearly incompressible
    # Tangential compliance of the whole dome bonded at its base (the part that is not local to the
    # contact): shearing a solid hemisphere at its apex, integrating dz / (G pi r(z)^2) over its narrowing
    # cross-section down to the contact radius a gives ln(2R/a) / (G pi R); bending adds to it
    # (``dome_bending_factor`` of the shear part: for a body as stubby as a hemisphere, height/width 0.5,
    # Timoshenko's ratio of bending to shear deflection is of order 0.5). It makes the whole visible
    # surface move when the tip is sheared, as in the real recording.
    dome_bending_factor: float = 0.5

    @property
    def shear_modulus_pa(self) -> float:
        return self.youngs_pa / (2.0 * (1.0 + self.poisson))

    def local_shear_compliance(self, shear_modulus_pa: float, a_m: float) -> float:
        """Mindlin: tangential compliance of the contact spot of radius ``a_m`` on one gel, (2-nu)/(8 G a)."""
        return (2.0 - self.poisson) / (8.0 * shear_modulus_pa * max(a_m, 1e-5))

    def dome_shear_compliance(self, shear_modulus_pa: float, a_m: float) -> float:
        """Shear plus bending of the whole dome, loaded at a spot of radius ``a_m`` (see above)."""
        r = self.radius_m
        log_term = math.log(max(2.0 * r / max(a_m, 1e-5), 1.0))
        return log_term * (1.0 + self.dome_bending_factor) / (shear_modulus_pa * math.pi * r)


GEL = GelSpec()


@dataclass(frozen=True)
class FingerGeometry:
    """Planar kinematics of one finger (the right one is the mirror image of the left one).

    Angles are the motors' joint angles (0 = finger straight out, as the reference code calibrates them).
    The proximal link's direction is measured from the outward axis (+y) towards the other finger (+x for
    the left finger); the distal link adds its joint angle. The dome sits at the end of the distal link with
    its axis along the link. ``half_base_m`` is chosen so that the bare gels touch at a proximal angle of
    about -0.50 rad, between the paper's open pose (-0.9) and its closing target (-0.35).
    """

    half_base_m: float = 10.3e-3  # half the distance between the two proximal axes
    proximal_m: float = 50e-3  # proximal joint axis to distal joint axis
    distal_m: float = 35e-3  # distal joint axis to the dome apex (XL330 horn + sensor body + dome)


GEOMETRY = FingerGeometry()


@dataclass(frozen=True)
class MotorSpec:
    """ROBOTIS XL330-M288-T (e-manual figures) and our reading of its position controller."""

    ticks_per_turn: int = 4096
    # Stall torque 0.52 N m at 1.47 A (5 V): torque constant at the output shaft ~ 0.354 N m / A
    # (gear losses included: it is the ratio of the two measured stall figures).
    torque_constant_nm_per_a: float = 0.52 / 1.47
    # Inertia at the output: the rotor (~7e-9 kg m^2 for a 12 mm coreless-class motor) times the gear ratio
    # squared (288.35^2 = 8.3e4) gives ~6e-4 kg m^2; the links (tens of grams at a few cm) add < 1e-4.
    inertia_proximal: float = 6.8e-4
    inertia_distal: float = 6.2e-4
    viscous_nm_s: float = 0.005  # gearbox viscous loss (a few % of the controller's own damping)
    coulomb_nm: float = 0.006  # gearbox Coulomb friction, smoothed (backdriving an XL330 takes a few mN m)
    coulomb_vel: float = 0.05  # rad/s over which the Coulomb term is smoothed (tanh)
    # Controller scaling: the e-manual gives KPP = P/128, KPI = I/65536, KPD = D/16. It does not state the
    # time base of the derivative; we take the error in ticks, its rate in rev/min and the output in mA.
    # With P 600 / D 500 that is 1.08 N m/rad and 0.106 N m s/rad: a damping ratio of about 2 on the
    # inertia above, i.e. the well-damped, non-oscillating joint that the real gripper is.
    max_current_ma: float = 1750.0  # factory Current_Limit


MOTOR = MotorSpec()

# Stick-slip: after a slip event the sliding interface overshoots below the kinetic level by this fraction of
# (static - kinetic) before it sticks again (0 = critically damped slide, 1 = undamped inertial slider). The
# silicone's loss factor (~0.2-0.3) damps the slide strongly; 0.5 keeps a visible sawtooth.
SLIP_OVERSHOOT = 0.5
# Stick-slip of elastomer and fabric contacts is a low-speed phenomenon: above a critical sliding speed of
# the order of mm/s the contact slides steadily (the velocity-weakening of friction is exhausted and the
# system's damping wins). Below it a slipping interface re-sticks at once.
STICK_SLIP_VELOCITY = 2e-3  # m/s


@dataclass(frozen=True)
class TrialParams:
    """Everything a trial draws at random, from its seed only (never from the layer count).

    Per-interface values are drawn for the largest stack (``MAX_LAYERS + 1`` interfaces) whatever the
    actual count, so that the draws, and the random stream behind them, are the same for every layer count.
    """

    friction_common: float  # humidity / cleanliness: one factor for every interface of the trial
    friction_interface: tuple[float, ...]  # one factor per interface position (MAX_LAYERS + 1)
    kinetic_ratio: tuple[float, ...]  # per interface, multiplies the nominal kinetic/static ratio
    gel_modulus_scale: tuple[float, float]  # left, right gel: temperature and viscoelastic history
    force_gain: float  # the calibrated wrench network's scale error on Fx
    force_bias_n: float  # ... and its offset
    force_noise_n: float  # ... and its frame-to-frame noise (std)
    placement_m: tuple[float, float]  # out-of-plane offset of the contact centroid on each dome
    led_gain: tuple[tuple[float, ...], tuple[float, ...]]  # per LED, per sensor
    exposure: tuple[float, float]  # overall brightness, per sensor
    noise_dn: tuple[float, float]  # sensor noise std in 8-bit counts, per sensor
    noise_seed: int  # for the frame-to-frame sensor noise

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


N_LEDS = 6  # five LEDs and the centre's diffuse glow (see render.LEDS)


def sample_params(seed: int) -> TrialParams:
    """Draw one trial's random physical parameters from ``seed``.

    Ranges and their reasons:

    * friction: a common log-normal factor (sigma 0.10; humidity and surface contamination move elastomer
      and fabric friction by +-10-20 % between sessions) times an independent per-interface factor (sigma
      0.10; a different spot of the sheet at each interface): about 14 % in all, the "15-20 %" order of
      magnitude of repeated friction measurements on textiles and paper.
    * kinetic/static ratio: +-5 % per interface.
    * gel modulus: log-normal sigma 0.08 per sensor: silicone's modulus drifts by about 1 % per degC and
      with its recent loading (viscoelastic creep, Mullins softening); a 15-30 degC lab gives +-8 %.
      Since the Hertz indentation goes as E^(-2/3), this moves the closing angle by about one silk layer.
    * force estimate: the image-to-wrench network of the calibrated sensor errs by a few % in gain
      (sigma 0.05) and ~0.1 N in offset (sigma 0.08 N), with 0.04 N frame-to-frame noise (DenseTact 2.0
      reports force errors of the order of 0.1 N).
    * placement: the contact centroid sits up to +-2 mm off the finger's plane on the dome (how the sheet is
      fed into the gripper, wrinkles).
    * LEDs: +-6 % per LED (log-normal; LED current and temperature), +-4 % overall exposure.
    * sensor noise: 1.5 to 3 counts (8-bit) of Gaussian noise, a typical small USB camera at low gain.
    """
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0xD7,)))
    n_if = MAX_LAYERS + 1
    friction_common = float(np.exp(rng.normal(0.0, 0.10)))
    friction_interface = tuple(float(v) for v in np.exp(rng.normal(0.0, 0.10, n_if)))
    kinetic_ratio = tuple(float(v) for v in rng.uniform(0.95, 1.05, n_if))
    gel = tuple(float(v) for v in np.exp(rng.normal(0.0, 0.08, 2)))
    force_gain = float(np.exp(rng.normal(0.0, 0.05)))
    force_bias = float(rng.normal(0.0, 0.08))
    force_noise = 0.04
    placement = tuple(float(v) for v in rng.uniform(-2e-3, 2e-3, 2))
    led = tuple(tuple(float(v) for v in np.exp(rng.normal(0.0, 0.06, N_LEDS))) for _ in range(2))
    exposure = tuple(float(v) for v in rng.normal(1.0, 0.04, 2))
    noise = tuple(float(v) for v in rng.uniform(1.5, 3.0, 2))
    noise_seed = int(rng.integers(0, 2**31 - 1))
    return TrialParams(
        friction_common=friction_common,
        friction_interface=friction_interface,
        kinetic_ratio=kinetic_ratio,
        gel_modulus_scale=gel,  # type: ignore[arg-type]
        force_gain=force_gain,
        force_bias_n=force_bias,
        force_noise_n=force_noise,
        placement_m=placement,  # type: ignore[arg-type]
        led_gain=led,  # type: ignore[arg-type]
        exposure=exposure,  # type: ignore[arg-type]
        noise_dn=noise,  # type: ignore[arg-type]
        noise_seed=noise_seed,
    )


@dataclass
class Interface:
    """One Coulomb contact of the series chain."""

    kind: str  # "gel-gel", "gel-material" or "material-material"
    mu_s: float
    mu_k: float
    slips: int = 0  # slip events so far (diagnostics)


@dataclass
class Stack:
    """The sheets between the fingertips: gel | layer 1 | ... | layer n | gel."""

    material: Material
    layers: int
    params: TrialParams
    interfaces: list[Interface] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rebuild()

    def rebuild(self) -> None:
        m, p, n = self.material, self.params, self.layers
        out: list[Interface] = []
        for i in range(n + 1):
            if n == 0:
                kind, mu_s, mu_k = "gel-gel", MU_S_GEL_GEL, MU_K_GEL_GEL
            elif i == 0 or i == n:
                kind, mu_s, mu_k = "gel-material", m.mu_s_gel, m.mu_k_gel
            else:
                kind, mu_s, mu_k = "material-material", m.mu_s_self, m.mu_k_self
            scale = p.friction_common * p.friction_interface[i]
            ratio = min(mu_k / mu_s * p.kinetic_ratio[i], 0.98)
            out.append(Interface(kind, mu_s * scale, mu_s * scale * ratio))
        self.interfaces = out

    @property
    def thickness_m(self) -> float:
        return self.layers * self.material.thickness_m

    def compression(self, pressure_pa: float) -> float:
        return self.layers * self.material.compression(pressure_pa)

    def shear_compliance(self, area_m2: float) -> float:
        """Through-thickness shear compliance (m/N) of all layers over a contact of ``area_m2``."""
        if self.layers == 0 or area_m2 <= 0.0:
            return 0.0
        return self.layers * self.material.thickness_m / (self.material.shear_modulus_pa * area_m2)

    def weakest(self) -> Interface:
        return min(self.interfaces, key=lambda f: f.mu_s)


def hertz_constant(e1: float, e2: float, nu: float, r1: float, r2: float) -> tuple[float, float]:
    """(c, R_eff) of two elastic spheres: N = c * delta^1.5, contact radius a = sqrt(R_eff * delta)."""
    e_star = 1.0 / ((1 - nu * nu) / e1 + (1 - nu * nu) / e2)
    r_eff = r1 * r2 / (r1 + r2)
    return 4.0 / 3.0 * e_star * math.sqrt(r_eff), r_eff
