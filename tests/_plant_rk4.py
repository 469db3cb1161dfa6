"""A plain-Python RK4 of the plant (spec §1) for fast closed-loop tests of the laws.

This is a test oracle and mock slave, not the product's plant (that is the FMU): it
integrates the same equations so a law can be checked in milliseconds without fmpy.
"""

from __future__ import annotations

import math

from controller_service.robot import ReferenceSample

PAPER_Q0 = (-2.0, -1.0, math.atan(math.pi), 0.0)


def paper_reference(t: float, amplitude: float = 1.0, omega: float = math.pi) -> ReferenceSample:
    """x_d = t, y_d = A sin(ωt) with exact derivatives (the paper's trajectory)."""
    s, c = math.sin(omega * t), math.cos(omega * t)
    return ReferenceSample(t, 1.0, 0.0, 0.0, amplitude * s, amplitude * omega * c,
                           -amplitude * omega ** 2 * s, -amplitude * omega ** 3 * c)


def _f(q, v1, v2, l, d):
    return (math.cos(q[2]) * v1 + d[0], math.sin(q[2]) * v1 + d[1],
            math.tan(q[3]) / l * v1 + d[2], v2 + d[3])


def rk4_step(q, v, h, *, l=0.5, phi_max=1.45, d=(0.0, 0.0, 0.0, 0.0)):
    """One RK4 step with v and d held; φ clamped afterwards."""
    v1, v2 = v
    k1 = _f(q, v1, v2, l, d)
    k2 = _f([q[i] + 0.5 * h * k1[i] for i in range(4)], v1, v2, l, d)
    k3 = _f([q[i] + 0.5 * h * k2[i] for i in range(4)], v1, v2, l, d)
    k4 = _f([q[i] + h * k3[i] for i in range(4)], v1, v2, l, d)
    out = [q[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(4)]
    out[3] = max(-phi_max, min(phi_max, out[3]))
    return tuple(out)


def closed_loop(law, steps, *, h=1e-3, q0=PAPER_Q0, reference=paper_reference, noise=None,
                disturbance=None):
    """Run ``law`` against the RK4 plant; yield (k, q, ref, v, diagnostics) per step.

    ``noise(k) -> 4-tuple`` is added to the measurement; ``disturbance(t) -> 4-tuple`` to the plant.
    """
    q = tuple(q0)
    for k in range(steps):
        t = k * h
        ref = reference(t)
        meas = q if noise is None else tuple(a + b for a, b in zip(q, noise(k)))
        v = law.step(k, meas, ref)
        yield k, q, ref, v, law.diagnostics
        d = disturbance(t) if disturbance is not None else (0.0, 0.0, 0.0, 0.0)
        q = rk4_step(q, v, h, l=law.geometry.l, phi_max=law.geometry.phi_max, d=d)
