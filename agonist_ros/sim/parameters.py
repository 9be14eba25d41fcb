"""
Every assumed number of the simulator, in one place, each with its reason.

What the paper gives is marked *paper*; everything else is an assumption chosen to be
physically plausible for the SQUSE low-pressure muscles and to reproduce the behaviour the
paper reports (and blames on its non-idealities), never to hit a particular number.

Units: m, kg, s, N, rad; pressures in MPa (gauge) as everywhere in agonist_ros.

Overrides: :func:`sim_parameters` takes keyword overrides by field name (for example
``Plant.from_config('one_dof', flexor_arm_ratio=1.0, coulomb=0.0)``); an unknown name raises
TypeError listing the known ones.
"""

from dataclasses import dataclass, fields, replace
import math


@dataclass(frozen=True)
class MuscleData:
    """One McKibben muscle as characterised in Table 3 (at the rated pressure)."""

    length: float            # m, maximum (natural, un-pressurised) length x0
    contraction: float       # max contraction ratio at RATED_PRESSURE (force 0 there)
    max_force: float         # N, force at zero contraction and RATED_PRESSURE


#: *paper* Table 3, 1-DOF joint model.
EXTENSOR_1DOF = MuscleData(length=44.6e-3, contraction=0.316, max_force=28.5)
FLEXOR_1DOF = MuscleData(length=45.0e-3, contraction=0.324, max_force=29.4)


@dataclass(frozen=True)
class SimParameters:
    """Assumed numbers of the simulator (see the comment on each field for its reason)."""

    # -- integration -------------------------------------------------------------------
    # Fixed step. 1 ms keeps omega*dt < 0.2 for the stiffest joint (a fingertip link at
    # 0.2 MPa, ~170 rad/s) so the semi-implicit Euler step is accurate (test_sim_plant
    # compares against 0.25 ms), and is cheap enough for the 17-DOF hand at > 20x real time.
    dt: float = 1e-3

    # -- muscle force (Tondu, paper eq. 25: F = pi r0^2 P a (1 - beta eps)^2 - b) -----------
    # 'tondu' (eq. 25, with the passive rubber term b) or 'linear' (eq. 26, F = P (alpha -
    # beta eps), the paper's linearisation used in the proof of section 3.6).
    force_law: str = 'tondu'
    # The rubber term b of eq. 25: 'constant' as the paper prints it (a threshold pressure,
    # below which the muscle does not pull, and a free contraction that shrinks with the
    # pressure: what makes P-bar, eq. 2), or 'scaled' with the pressure as in Tondu & Lopez
    # (2000), F = K P ((1 - beta eps)^2 - b / (K P0)): equal at the rated pressure P0, no
    # threshold, a free contraction independent of the pressure.
    rubber_term: str = 'constant'
    # Pressure needed just to inflate the thin rubber tube before the braid pulls: b is set
    # so that F(eps = 0) = 0 at this pressure. The SQUSE tubes are thin and soft, so a few
    # hundredths of an MPa; 0.03 MPa puts P-bar (eq. 2) between 0.1 and 0.15 MPa (paper
    # section 4.4: Ac = 0.1 MPa is below P-bar, 0.15 is not).
    p_threshold: float = 0.03
    # Kelvin-Voigt viscosity (paper eq. 18), proportional to pressure (the braid's
    # friction grows with the pressure pushing the fibres together): N s/m per MPa.
    # 150 N s/m/MPa gives the 1-DOF joint at Ac = 0.15 MPa a joint damping of 7e-4 N m s/rad
    # (9e-4 with joint_viscous), a damping ratio of ~0.4 at its stiffness of ~0.058 N m/rad.
    viscosity: float = 150.0
    # Manufacturing spread (paper section 4.4: "the qualities of the actuator properties
    # cannot be identical"): relative std of force gain, beta and threshold per muscle and
    # trial, drawn from the seeded RNG. 3 % is typical of hand-made McKibben muscles.
    variation: float = 0.03
    # Use one muscle (the mean of the two Table 3 muscles) for both sides of a 1-DOF pair: the
    # ideal joint of section 3.1 (with force_law='linear', flexor_arm_ratio=1, no friction it
    # is exactly the model of the proof in section 3.6).
    identical_muscles: bool = False

    # Dry friction of the braid on the tube (Tondu & Lopez 2000: the hysteresis of McKibben
    # muscles), a Coulomb force proportional to pressure, N per MPa: 1 N/MPa is ~0.7 % of
    # the maximum force at the rated pressure. It makes the joint's dead band grow with Ac and
    # is what remembers where a joint came from (the MP-delay effect of section 6.4).
    muscle_friction: float = 1.0

    # -- pneumatics (regulator + tube) -------------------------------------------------
    # First-order lag of regulator + tube volume + muscle volume. The paper blames the tube's
    # length and inner diameter for the slow response (section 6.4); 0.15 s for ~1 m of
    # 2 mm tube (Table 1) filling a 1 cm^3 muscle. 0 = no lag (the setpoint, after the
    # transport delay, is the muscle pressure).
    pressure_tau: float = 0.15
    # Time constant of venting / that of filling. Filling is driven by the supply, venting
    # by the muscle's own gauge pressure against the atmosphere, so at these low pressures
    # venting tends to be the slower; 1.0 (one lag for both) unless a study says otherwise.
    vent_tau_ratio: float = 1.0
    # Transport delay of the pressure wave along the tube plus the regulator's own loop.
    transport_delay: float = 0.03

    # -- 1-DOF joint (paper section 2.2, Fig. 2, eq. 19-23) -----------------------------------
    # Pulley radius of the extensor. 5.2 mm moves a 45 mm muscle by 0.18 in contraction
    # between 0 deg and a stop (eq. 22): from pre_contraction 0.08 to 0.26, inside the
    # free contraction of a muscle at 0.135 MPa (0.9 Ac at Ac = 0.15), so Ac >= 0.15 reaches
    # the +-90 deg stops and Ac = 0.1 does not (P-bar, eq. 2).
    pulley_radius: float = 5.2e-3
    # Ratio flexor arm / extensor arm. 1.0 is the ideal pulley of section 3; the real joint's
    # flexor arm is longer (paper Fig. 12, section 5.4, the paper's cause of the feedforward
    # error of Figs. 10-11). 1.15 shifts the feedforward steady states toward flexion by a
    # few degrees; most of that error is the square-root shape of eq. 25's balance, on both
    # sides of 0 deg alike (docs/paper_reproduction.md, feedforward error).
    flexor_arm_ratio: float = 1.15
    # Contraction of both muscles when the joint is at mid-range (paper: "connected with a
    # driving pulley at length x-bar"). 0.08 leaves room for the contracting muscle's stroke;
    # the stretched one reaches eps = -0.10 at a stop (the braid is then stiff, eq. 25 holds).
    pre_contraction: float = 0.08
    # Link + pulley inertia: a 20 g, 60 mm polycarbonate link about its end, m l^2 / 3.
    inertia: float = 2.4e-5
    # Joint viscous friction, N m s/rad (bearing grease).
    joint_viscous: float = 2e-4
    # Joint Coulomb friction, N m. The paper's residual error under PID (section 5.4). The
    # joint's stiffness at Ac = 0.15 MPa is ~0.058 N m/rad (the stiffness experiment), so
    # these 3e-4 N m alone are a +-0.3 deg dead band; with the braid friction of both
    # muscles (muscle_friction, ~8e-4 N m at 0.15 MPa) the joint sticks within +-1.1 deg,
    # +-1.7 deg at breakaway (stiction).
    coulomb: float = 3e-4
    # Static / kinetic friction ratio (stiction) of every Coulomb term: a stuck joint needs
    # this much more torque to break away, so an integrator hunts around the target instead
    # of creeping onto it: the residual error under PID that the paper reports (5.4).
    stiction: float = 1.5
    # Hard stops (paper Table 2: 180 deg range), rad. Modelled as inelastic constraints
    # (position clamped, inward velocity removed): unconditionally stable at any step.
    stop_margin: float = 0.0

    # -- fingers (paper sections 3.5, 6; Fig. 6) ---------------------------------------------
    # Flexors of DIP and PIP sit in the finger and are short; the MP flexor and the extensor
    # run to the palm. The one extensor spans all three joints and is the longest muscle
    # (paper section 6.4: "the extensor was longer than the flexors of the DIP and PIP").
    finger_flexor_length: float = 30e-3
    finger_mp_flexor_length: float = 45e-3
    finger_extensor_length: float = 90e-3
    # Finger muscles are the same design, so force scales with the 1-DOF muscles (Table 3).
    finger_max_force: float = 29.0
    finger_contraction: float = 0.32
    # The finger muscles are thinner (Table 1: 18 mm and up), so their rubber tube needs
    # less pressure before the braid pulls.
    finger_p_threshold: float = 0.01
    # Strain swing of a flexor over half of its joint's range, and the pre-contraction at
    # mid-range, as for the 1-DOF joint.
    finger_stroke: float = 0.125
    # Extensor moment arm / flexor moment arm at DIP and PIP. The extensor's dominance comes
    # from its length (paper 6.4); with equal arms the DIP (lowest pressure, eq. 17) would
    # not flex at all, so its hood is assumed to sit closer to the joint (0.85).
    finger_extensor_arm_ratio: float = 0.85
    # MP: the flexor's arm is longer than the extensor's (paper section 6.4, Fig. 12).
    mp_flexor_arm_ratio: float = 1.12
    # Relative growth of every finger flexor's moment arm per rad of flexion, from its value
    # at full extension: r(theta) = r (1 + s (0 - theta)). A flexor tendon without pulleys
    # bowstrings away from the joint as it flexes. 0 = constant arms (the pulley of section
    # 3); the MP-delay study sets it to ask whether a growing arm makes the flexed posture
    # self-holding (then the activation order would decide the posture without friction).
    finger_flexor_arm_slope: float = 0.0
    # Link inertias about each joint: distal phalanx (5 g, 25 mm), middle (8 g, 30 mm),
    # proximal incl. the distal links (25 g, 45 mm).
    finger_inertia: tuple = (1.0e-6, 2.5e-6, 1.7e-5)
    finger_viscous: float = 2e-5
    # Coulomb friction of the finger joints: small pins in polycarbonate, +-1 deg band.
    finger_coulomb: float = 1.5e-4
    # Wrist and thumb-rotation pairs of the full hand: 1-DOF pairs with a heavier link.
    wrist_inertia: float = 3e-4

    def validate(self) -> 'SimParameters':
        """Return self, or raise ValueError naming the bad field."""
        if self.force_law not in ('tondu', 'linear'):
            raise ValueError(f'force_law = {self.force_law!r} must be tondu or linear')
        if self.rubber_term not in ('constant', 'scaled'):
            raise ValueError(f'rubber_term = {self.rubber_term!r} must be constant or scaled')
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ('force_law', 'rubber_term', 'finger_inertia'):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f'{f.name} = {v!r} must be a finite number >= 0')
        if self.dt <= 0.0 or self.dt > 5e-3:
            raise ValueError(f'dt = {self.dt!r} s must be in (0, 5 ms]')
        for name in ('flexor_arm_ratio', 'mp_flexor_arm_ratio', 'inertia', 'pulley_radius',
                     'vent_tau_ratio'):
            if getattr(self, name) <= 0.0:
                raise ValueError(f'{name} must be > 0')
        if len(self.finger_inertia) != 3 or min(self.finger_inertia) <= 0.0:
            raise ValueError('finger_inertia needs three values > 0 (DIP, PIP, MP)')
        return self


def sim_parameters(**overrides) -> SimParameters:
    """Return the default parameters with ``overrides`` applied and validated."""
    known = {f.name for f in fields(SimParameters)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f'unknown simulator parameter(s) {unknown}; known: {sorted(known)}')
    return replace(SimParameters(), **overrides).validate()


@dataclass(frozen=True)
class SensorData:
    """Assumed properties of a joint-angle sensor."""

    rate_hz: float
    noise_std: float       # rad, white noise per sample
    latency: float         # s, from sampling to delivery
    quantisation: float    # rad, resolution of the reported angle


#: Ascension 3D Guidance (paper sections 4.2, 5.2): ~80 Hz per sensor with two sensors on a
#: hinge; 0.5 deg static angular accuracy datasheet-wise, here 0.15 deg RMS noise on the
#: relative angle, ~10 ms latency, 0.01 deg resolution.
TRACKER = SensorData(rate_hz=80.0, noise_std=math.radians(0.15), latency=0.010,
                     quantisation=math.radians(0.01))

#: Measurand ShapeHand data glove (paper section 6.2): assumed 100 Hz stream, noisier bend
#: sensors (0.3 deg RMS), 20 ms latency (network stream), 0.1 deg resolution.
GLOVE = SensorData(rate_hz=100.0, noise_std=math.radians(0.3), latency=0.020,
                   quantisation=math.radians(0.1))
