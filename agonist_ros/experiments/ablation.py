"""
The model's non-idealities, each removed on its own: the ablations of ``reproduce``.

Each variant is a name, what it removes, and the simulator overrides
(:func:`agonist_ros.sim.parameters.sim_parameters`) that remove it; ``model`` is the
simulator as it stands. A claim that survives a variant does not depend on what the variant
removes; a claim that fails without it is caused by it. The feedforward studies run a
variant without spread on one seed: its robots would differ in sensor noise only, which
feedforward does not read.
"""

from typing import Any, Dict, Mapping, NamedTuple


class Variant(NamedTuple):
    """One ablation: its name, what it removes, the simulator overrides."""

    name: str
    removes: str
    overrides: Mapping[str, Any]


VARIANTS = (
    Variant('model', 'nothing (the simulator as it stands)', {}),
    Variant('symmetric arms', 'the unequal moment arms (1-DOF flexor 1.15x, finger extensor '
            '0.85x, MP flexor 1.12x)',
            {'flexor_arm_ratio': 1.0, 'finger_extensor_arm_ratio': 1.0,
             'mp_flexor_arm_ratio': 1.0}),
    Variant('linear force', 'the Tondu force law: eq. 26, F = P (alpha - beta eps), as in the '
            "paper's proof", {'force_law': 'linear'}),
    Variant('no friction', 'the dry friction: joint Coulomb and braid friction (viscosity '
            'stays)', {'coulomb': 0.0, 'finger_coulomb': 0.0, 'muscle_friction': 0.0}),
    Variant('no pressure lag', 'the regulator and tube: no lag, no transport delay',
            {'pressure_tau': 0.0, 'transport_delay': 0.0}),
    Variant('b scaled with P', "the rubber term's threshold: b of eq. 25 scaled with P "
            '(Tondu & Lopez 2000) instead of constant', {'rubber_term': 'scaled'}),
    Variant('no spread', 'the manufacturing spread between robots (Table 3 muscles kept)',
            {'variation': 0.0}),
    Variant('equal muscles', 'the unequal muscles: 1-DOF pair from the mean of Table 3, no '
            'manufacturing spread', {'identical_muscles': True, 'variation': 0.0}),
)


def by_name() -> Dict[str, Variant]:
    """Return the variants by name."""
    return {v.name: v for v in VARIANTS}
