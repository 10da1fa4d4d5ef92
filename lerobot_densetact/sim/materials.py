"""Materials, the gel, and the per-trial variation of the simulated world.

Every number here is either a measured/published figure or a stated piece of physical reasoning; the
comment next to it says which. Nothing in this module (or anywhere in :mod:`lerobot_densetact.sim`) lets
the layer count reach the outputs except through the physical stack it builds: its thickness, its normal
and shear compliance and the friction at each of its interfaces.

Units are SI throughout (m, N, Pa, s) unless a name says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from lerobot_densetact.constants import MAX_LAYERS
from lerobot_densetact.kinematics import GEOMETRY, XL330_TORQUE_CONSTANT_NM_PER_A

# Rate-and-state friction (Dieterich 1979, Ruina 1983), regularised at zero slip rate (Rice & Ben-Zion 1996):
#     mu = a asinh(v / (2 V*) exp(psi / a)),   psi = mu0 + b ln(theta V* / D_c),   d theta/dt = 1 - v theta / D_c
# mu0 is the steady sliding friction at the reference speed V*; a > b gives steady sliding (rate strengthening),
# b > a a velocity-weakening contact that can stick-slip when the chain driving it is softer than
# k_c = N (b - a) / D_c. V* is the rub's scale: the tips' relative speed peaks at ~13 mm/s.
REFERENCE_SPEED = 1e-3  # m/s


@dataclass(frozen=True)
class Friction:
    """Rate-and-state friction of one pair of surfaces (see the module constants above)."""

    mu0: float  # steady sliding friction at REFERENCE_SPEED
    a: float  # direct (rate) effect
    b: float  # evolution (state) effect
    dc_m: float  # memory length of the contact population

    def steady(self, speed_m_s: float) -> float:
        """Steady-state friction at a sliding speed: mu0 + (a - b) ln(v / V*)."""
        return self.mu0 + (self.a - self.b) * math.log(max(speed_m_s, 1e-12) / REFERENCE_SPEED)

    def aged(self, hold_s: float) -> float:
        """The friction needed to slide at V* after ``hold_s`` of stationary contact (the static friction)."""
        theta = self.dc_m / REFERENCE_SPEED + hold_s
        return self.mu0 + self.b * math.log(theta * REFERENCE_SPEED / self.dc_m)


@dataclass(frozen=True)
class Material:
    """One thin sheet material, per layer."""

    name: str
    thickness_m: float  # uncompressed thickness of one layer
    compress_max: float  # fraction of the thickness lost under very high pressure (fibre packing limit)
    compress_p50_pa: float  # pressure at which half of ``compress_max`` is reached (van Wyk-like law)
    shear_modulus_pa: float  # effective through-thickness shear modulus of one layer
    bending_stiffness_nm: float  # bending stiffness D = E t^3 / 12 of one sheet, per unit width (N m)
    on_gel: Friction  # silicone gel on this material
    on_self: Friction  # this material on itself

    def compression(self, pressure_pa: float) -> float:
        """Thickness (m) one layer loses at a mean contact pressure ``pressure_pa``."""
        p = max(pressure_pa, 0.0)
        return self.thickness_m * self.compress_max * p / (p + self.compress_p50_pa)


# Rate and state parameters:
# * elastomer on anything: rubber friction rises with the logarithm of the sliding speed at low speeds, the
#   viscoelastic branch below the ~cm/s peak (Grosch 1963, Proc. R. Soc. A 274, 21): rate strengthening,
#   a > b; we take a 0.020, b 0.010, D_c 10 um (the scale of a soft contact's asperity junctions), so that
#   the gel contacts slide steadily and age by ~0.01 per e-fold of hold time.
# * paper on paper: Heslot et al. 1994 (Phys. Rev. E 49, 4973; Bristol board) and Baumberger & Caroli 2006
#   (Adv. Phys. 55, 279) measured a ~ 0.013, b ~ 0.02 and a memory length of about 1 um: velocity weakening,
#   hence creep and stick-slip below a critical stiffness.
# * silk on silk: woven filament fabric is velocity weakening too (the stick-slip of fabric-on-fabric
#   friction traces); we take a 0.010, b 0.016 and D_c 20 um, the scale of the fibres (silk filaments are
#   10-13 um across), for want of a direct rate-and-state measurement on silk.
# mu0 is each pair's kinetic friction (below).
_GEL_RSF = dict(a=0.020, b=0.010, dc_m=10e-6)

MATERIALS: dict[str, Material] = {
    # Thin silk (habotai-like plain weave). 0.16 mm a layer is the paper's figure. Woven fabric is very
    # compressible at low pressure (Kawabata KES-FB3 compression tests of light silks lose 20-40 % of their
    # thickness by 50 kPa); we take 35 % at most with half of it by 20 kPa. Through-thickness shear of a
    # thin weave is soft but, over a 4 mm contact, still ~50x stiffer than the gel (0.2 MPa). Silicone gel
    # on fabric: mu ~ 0.5-1.0 static (lower on smooth filament weaves such as silk, whose surface is nearly
    # flat); kinetic ~ 20 % below static: 0.56. Silk on silk is one of the most slippery fabric pairs
    # (fabric-on-fabric friction of silk ~ 0.2-0.3): kinetic 0.20. Bending: KES-FB2 bending rigidity of light
    # silks is ~0.01-0.05 gf cm^2/cm, i.e. 1e-6 to 5e-6 N m, about 1/100 of paper's: negligible for the rub.
    "cloth": Material(
        name="cloth",
        thickness_m=0.16e-3,
        compress_max=0.35,
        compress_p50_pa=20e3,
        shear_modulus_pa=0.2e6,
        bending_stiffness_nm=3e-6,
        on_gel=Friction(mu0=0.56, **_GEL_RSF),
        on_self=Friction(mu0=0.20, a=0.010, b=0.016, dc_m=20e-6),
    ),
    # 80 g/m^2 printer paper: 0.10 mm (typical caliper 100-110 um). Paper is dense: a few % compression at
    # tens of kPa (we take 10 % at most, half by 50 kPa). Through-thickness shear modulus of paper is of the
    # order of 10-100 MPa, i.e. rigid next to the gel. Silicone on paper: mu ~ 0.5-0.9 static, kinetic 0.52.
    # Paper on paper: static 0.4-0.6, kinetic 0.3-0.4 (the classic inclined-plane figures for copy paper):
    # 0.35. Paper on paper is thus much closer to gel on paper than silk on silk is to gel on silk. Bending:
    # copy paper's elastic modulus is 3-5 GPa (machine direction), so D = E t^3 / 12 = 3e-4 N m a sheet.
    "paper": Material(
        name="paper",
        thickness_m=0.10e-3,
        compress_max=0.10,
        compress_p50_pa=50e3,
        shear_modulus_pa=20e6,
        bending_stiffness_nm=3e-4,
        on_gel=Friction(mu0=0.52, **_GEL_RSF),
        on_self=Friction(mu0=0.35, a=0.013, b=0.020, dc_m=1e-6),
    ),
}

# Gel on gel (0 layers): soft platinum silicone on itself is tacky, mu well above 1 (1.5-3 reported for
# soft elastomer pairs); kinetic 1.5. It is the highest of all the pairs, as DESIGN.md asks.
GEL_ON_GEL = Friction(mu0=1.5, **_GEL_RSF)

# Partial slip (Mindlin 1949; Mindlin & Deresiewicz 1953): under a shear Q below mu N a Hertz contact sticks
# in its centre and slips in an annulus that grows with Q, so its tangential displacement is
#     delta = 3 mu N / (16 G* a) [1 - (1 - Q / (mu N))^(2/3)],
# whose compliance grows from the linear (2 - nu) / (8 G a) at Q = 0 without bound as Q -> mu N. The traction is
# the same through a thin stack, so the annulus opens at the weakest interface. Contact area falls under shear
# too: for PDMS spheres on glass it shrinks quadratically with the shear, by ~20 % at the onset of sliding
# (Sahli et al. 2018, PNAS 115, 471): the local compliance then grows as 1/a.
AREA_LOSS_AT_SLIP = 0.20
# Where the sheets leave the grasp they must bend to follow a tilt of the contact plane: a sheet of bending
# stiffness D over a width w, free to bend over a length L, resists with a moment D w / L per radian. The
# sheets of a stack slide on each other, so their stiffnesses add (n D w / L). We take the contact's width
# scale (w = 30 mm) and the distance to where the sheet hangs free (L = 20 mm).
BENDING_WIDTH_M = 30e-3
BENDING_LENGTH_M = 20e-3
# What counts as sliding, for diagnostics only (the dynamics knows no threshold): the interfaces' summed slip
# rate above 0.5 mm/s (the drive's relative speed peaks at ~13 mm/s). A slip event (stick-slip) is a collapse
# of the shear faster than 5 N/s: the rub's own unloading, ~1 N over a quarter period, is below 1.6 N/s at the
# paper's 4 s period and 3.2 N/s at rub_test's 2 s.
SLIDE_SPEED = 0.5e-3
SLIP_EVENT_DROP_RATE = 5.0


@dataclass(frozen=True)
class GelSpec:
    """The DenseTact 2.0 hemispherical gel (nominal values; each trial scales the modulus)."""

    radius_m: float = GEOMETRY.dome_radius_m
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
class MotorSpec:
    """ROBOTIS XL330-M288-T (e-manual figures) and our reading of its position controller."""

    ticks_per_turn: int = 4096
    torque_constant_nm_per_a: float = XL330_TORQUE_CONSTANT_NM_PER_A  # ~0.354 N m / A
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


@dataclass(frozen=True)
class TrialParams:
    """Everything a trial draws at random, from its seed only (never from the layer count).

    Per-interface values are drawn for the largest stack (``MAX_LAYERS + 1`` interfaces) whatever the
    actual count, so that the draws, and the random stream behind them, are the same for every layer count.
    """

    friction_common: float  # humidity / cleanliness: one factor for every interface of the trial
    friction_interface: tuple[float, ...]  # one factor per interface slot (MAX_LAYERS + 1; Stack.rebuild)
    memory_scale: tuple[float, ...]  # per interface, multiplies the rate-and-state memory length D_c
    gel_modulus_scale: tuple[float, float]  # left, right gel: temperature and viscoelastic history
    wrench_gain: tuple[float, ...]  # the calibrated wrench network's scale error, per axis (fx .. tz)
    wrench_bias: tuple[float, ...]  # ... its offset per axis (N, N m)
    wrench_noise: tuple[float, ...]  # ... its frame-to-frame noise per axis (std; N, N m)
    placement_m: tuple[float, float]  # out-of-plane offset of the contact centroid on each dome
    led_gain: tuple[tuple[float, ...], tuple[float, ...]]  # per LED, per sensor
    exposure: tuple[float, float]  # overall brightness, per sensor
    noise_dn: tuple[float, float]  # sensor noise std in 8-bit counts, per sensor
    noise_seed: int  # for the frame-to-frame sensor noise

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


# The image-to-wrench network's output ranges (DESIGN.md: its outputs are de-normalised to Fx, Fy in
# [-5.5, 5.5] N, Fz in [-11, 3] N, Tx, Ty in [-0.25, 0.25] N m, Tz in [-0.05, 0.05] N m): their widths.
WRENCH_RANGE = np.array([11.0, 11.0, 14.0, 0.5, 0.5, 0.1])
# Its error, as a fraction of each axis' range: an offset of 0.08 N and a noise of 0.04 N on Fx (DenseTact 2.0
# force errors are of the order of 0.1 N), the same fractions on the other axes. A real estimator errs on
# every axis, so no recorded axis is constant (a planar model's true Fz is exactly 0).
WRENCH_BIAS_FRACTION = 0.08 / 11.0
WRENCH_NOISE_FRACTION = 0.04 / 11.0

N_LEDS = 6  # five LEDs and the centre's diffuse glow (see render.LEDS)


# Within one session the gels' modulus still moves from trial to trial: the room's temperature wanders and
# each squeeze leaves its viscoelastic history. At silicone's ~1 % per degC, 1 % is about 1 degC of
# wandering within a session; no measurement of it is on record, so benchmarks/bench_sessions.py reports how
# the 2 vs 3 contrast depends on it instead of resting on this value.
WITHIN_SESSION_MODULUS = 0.01


@dataclass(frozen=True)
class RecordingSession:
    """What the trials of one recording session share (:func:`sample_recording_session`): the lab's
    temperature (hence the gels' modulus), its humidity and the surfaces' cleanliness (the friction's common
    factor), the lighting and the cameras' gain, and the wrench network's calibration error."""

    friction_common: float
    gel_modulus_scale: tuple[float, float]
    wrench_gain: tuple[float, ...]
    wrench_bias: tuple[float, ...]
    led_gain: tuple[tuple[float, ...], tuple[float, ...]]
    exposure: tuple[float, float]
    noise_dn: tuple[float, float]
    # How far each trial's gel modulus wanders from the session's (log-normal sigma).
    within_session_modulus: float = WITHIN_SESSION_MODULUS


# The trial's parameters a session shares: those of its fields a trial has too.
RECORDING_SESSION_FIELDS = tuple(
    f for f in RecordingSession.__dataclass_fields__ if f in TrialParams.__dataclass_fields__
)


def sample_recording_session(seed: int) -> RecordingSession:
    """One recording session's shared parameters, from ``seed``: those a trial of its own session draws
    from that seed, so they vary between sessions as they vary between such trials."""
    params = sample_params(seed)
    return RecordingSession(**{k: getattr(params, k) for k in RECORDING_SESSION_FIELDS})


def sample_params(seed: int, recording_session: RecordingSession | None = None) -> TrialParams:
    """Draw one trial's random physical parameters from ``seed``: with ``recording_session``, the ones its
    session shares (:class:`RecordingSession`, each gel's modulus wandering by the session's
    ``within_session_modulus``), else every one of its own (a session of one trial).

    Ranges and their reasons:

    * friction: a common log-normal factor (sigma 0.10; humidity and surface contamination move elastomer
      and fabric friction by +-10-20 % between sessions) times an independent per-interface factor (sigma
      0.10; a different spot of the sheet at each interface): about 14 % in all, the "15-20 %" order of
      magnitude of repeated friction measurements on textiles and paper.
    * rate-and-state memory length: log-normal sigma 0.3 per interface (the asperity or fibre scale differs
      from spot to spot of a sheet).
    * gel modulus: log-normal sigma 0.08 per sensor: silicone's modulus drifts by about 1 % per degC and
      with its recent loading (viscoelastic creep, Mullins softening); a 15-30 degC lab gives +-8 %.
      Since the Hertz indentation goes as E^(-2/3), this moves the closing angle by about one silk layer.
    * wrench estimate: the image-to-wrench network of the calibrated sensor errs on every axis by a few %
      in gain (sigma 0.05) and in offset and frame-to-frame noise by the fractions of each axis' range
      that 0.08 N and 0.04 N are of Fx's (``WRENCH_BIAS_FRACTION``, ``WRENCH_NOISE_FRACTION``).
    * placement: the contact centroid sits up to +-2 mm off the finger's plane on the dome (how the sheet is
      fed into the gripper, wrinkles).
    * LEDs: +-6 % per LED (log-normal; LED current and temperature), +-4 % overall exposure.
    * sensor noise: 1.5 to 3 counts (8-bit) of Gaussian noise, a typical small USB camera at low gain.

    A session (:class:`RecordingSession`) shares the friction's common factor, the gels' modulus, the wrench
    estimate's gain and offset, the LEDs, the exposure and the noise level; each trial draws the rest (the
    friction and memory of each interface, the placement, the frames' noise).
    """
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0xD7,)))
    n_if = MAX_LAYERS + 1
    # The draws keep the order they had before sessions existed, so a trial of its own session is the
    # trial it was.
    friction_common = float(np.exp(rng.normal(0.0, 0.10)))
    friction_interface = tuple(float(v) for v in np.exp(rng.normal(0.0, 0.10, n_if)))
    memory_scale = tuple(float(v) for v in np.exp(rng.normal(0.0, 0.30, n_if)))
    gel = tuple(float(v) for v in np.exp(rng.normal(0.0, 0.08, 2)))
    gain = tuple(float(v) for v in np.exp(rng.normal(0.0, 0.05, 6)))
    bias = tuple(float(v) for v in rng.normal(0.0, WRENCH_BIAS_FRACTION * WRENCH_RANGE))
    noise = tuple(float(v) for v in WRENCH_NOISE_FRACTION * WRENCH_RANGE)
    placement = tuple(float(v) for v in rng.uniform(-2e-3, 2e-3, 2))
    led = tuple(tuple(float(v) for v in np.exp(rng.normal(0.0, 0.06, N_LEDS))) for _ in range(2))
    exposure = tuple(float(v) for v in rng.normal(1.0, 0.04, 2))
    noise_dn = tuple(float(v) for v in rng.uniform(1.5, 3.0, 2))
    noise_seed = int(rng.integers(0, 2**31 - 1))
    params = TrialParams(
        friction_common=friction_common,
        friction_interface=friction_interface,
        memory_scale=memory_scale,
        gel_modulus_scale=gel,  # type: ignore[arg-type]
        wrench_gain=gain,
        wrench_bias=bias,
        wrench_noise=noise,
        placement_m=placement,  # type: ignore[arg-type]
        led_gain=led,  # type: ignore[arg-type]
        exposure=exposure,  # type: ignore[arg-type]
        noise_dn=noise_dn,  # type: ignore[arg-type]
        noise_seed=noise_seed,
    )
    if recording_session is None:
        return params
    session = recording_session
    wander = np.exp(rng.normal(0.0, session.within_session_modulus, 2))
    shared = {k: getattr(session, k) for k in RECORDING_SESSION_FIELDS}
    shared["gel_modulus_scale"] = tuple(
        float(v * w) for v, w in zip(session.gel_modulus_scale, wander, strict=True)
    )
    return replace(params, **shared)


@dataclass(frozen=True)
class SessionDrift:
    """How far a recording session's slow nuisance changes move a trial from its first trial to its last
    (the nominal drift; ``densetact simulate --drift`` scales it). None of them knows the stack.

    * ``gel_modulus``: -5 %. The gel warms by about 5 degC over a session of hours (its LEDs and the lab),
      and silicone's modulus falls by about 1 % per degC (see :func:`sample_params`); softer gels close
      further, so the grasp angle drifts by about half a silk layer.
    * ``exposure``: -3 %. White LEDs lose about 0.3 % of their flux per degC of junction temperature
      (typical datasheet derating); a 10 degC warm-up.
    * ``wrench_bias``: +1 trial-to-trial offset spread (``WRENCH_BIAS_FRACTION`` of each axis' range): the
      image-to-wrench network sees a warmer, dimmer gel and its offsets move. This is a stated assumption
      (no drift of the calibrated sensor is on record), chosen as large as the spread it already has.
    * ``friction``: +10 %: the humidity and contamination change that :func:`sample_params` allows between
      sessions, here spread over one session.
    """

    gel_modulus: float = -0.05
    exposure: float = -0.03
    wrench_bias: float = 1.0
    friction: float = 0.10


SESSION_DRIFT = SessionDrift()


def drift_params(params: TrialParams, position: float, drift: float = SESSION_DRIFT) -> TrialParams:
    """``params`` of a trial recorded at ``position`` in its session (-0.5 for the first trial, +0.5 for the
    last; 0 is the session's middle, where the drift is none), moved by the session's slow drift."""
    if position == 0.0:
        return params
    gel = tuple(v * (1.0 + drift.gel_modulus * position) for v in params.gel_modulus_scale)
    exposure = tuple(v * (1.0 + drift.exposure * position) for v in params.exposure)
    bias_step = drift.wrench_bias * position * WRENCH_BIAS_FRACTION * WRENCH_RANGE
    bias = tuple(float(v + d) for v, d in zip(params.wrench_bias, bias_step, strict=True))
    return replace(
        params,
        friction_common=params.friction_common * (1.0 + drift.friction * position),
        gel_modulus_scale=gel,
        exposure=exposure,
        wrench_bias=bias,
    )


@dataclass
class Interface:
    """One frictional contact of the series chain, with its own rate-and-state friction and state."""

    kind: str  # "gel-gel", "gel-material" or "material-material"
    friction: Friction  # this trial's parameters at this interface (nominal times the trial's draws)
    theta_s: float = 0.0  # the state variable: the contact population's age (s)
    slip_m: float = 0.0  # relative displacement slipped so far (diagnostics)

    def __post_init__(self) -> None:
        if self.theta_s <= 0.0:
            self.theta_s = self.friction.dc_m / REFERENCE_SPEED  # a fresh contact

    @property
    def strength(self) -> float:
        """psi: the friction needed to slide at the reference speed in the present state."""
        f = self.friction
        return f.mu0 + f.b * math.log(self.theta_s * REFERENCE_SPEED / f.dc_m)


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
        """Fresh interfaces (unaged, unslipped) for the present layer count."""
        m, p, n = self.material, self.params, self.layers
        out: list[Interface] = []
        for i in range(n + 1):
            if n == 0:
                kind, nominal = "gel-gel", GEL_ON_GEL
            elif i == 0 or i == n:
                kind, nominal = "gel-material", m.on_gel
            else:
                kind, nominal = "material-material", m.on_self
            # The right gel's contact keeps the last slot at every layer count, as the left gel's keeps the
            # first: a layer more or less leaves both gels' own contacts with the draws they had.
            slot = MAX_LAYERS if 0 < n == i else i
            scale = p.friction_common * p.friction_interface[slot]
            friction = Friction(
                mu0=nominal.mu0 * scale, a=nominal.a, b=nominal.b, dc_m=nominal.dc_m * p.memory_scale[slot]
            )
            out.append(Interface(kind, friction))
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

    @property
    def bending_stiffness_nm_per_rad(self) -> float:
        """Moment per radian of tilt with which the sheets resist a tilt of the contact plane (n D w / L)."""
        return self.layers * self.material.bending_stiffness_nm * BENDING_WIDTH_M / BENDING_LENGTH_M


def hertz_constant(e1: float, e2: float, nu: float, r1: float, r2: float) -> tuple[float, float]:
    """(c, R_eff) of two elastic spheres: N = c * delta^1.5, contact radius a = sqrt(R_eff * delta)."""
    e_star = 1.0 / ((1 - nu * nu) / e1 + (1 - nu * nu) / e2)
    r_eff = r1 * r2 / (r1 + r2)
    return 4.0 / 3.0 * e_star * math.sqrt(r_eff), r_eff
