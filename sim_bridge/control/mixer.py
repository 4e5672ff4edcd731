"""Quad-X mixer: collective thrust + body torques -> four rotor speeds, attitude first.

Rotor order and geometry follow PX4's quad X (body FRD, ``d = arm / sqrt(2)``)::

    1 front-right (+d, +d) CCW      3 front-left (+d, -d) CW
    2 rear-left   (-d, -d) CCW      4 rear-right (-d, +d) CW

A rotor pushes along body -z with ``f = k_f w^2``; its drag torque on the body is
``+c f`` about body z for a CCW rotor and ``-c f`` for a CW one (``c = k_m / k_f``), so::

    T  = f1 + f2 + f3 + f4
    tx = d (-f1 + f2 + f3 - f4)      (roll, right side up is negative)
    ty = d ( f1 - f2 + f3 - f4)      (pitch, nose up is positive)
    tz = c ( f1 + f2 - f3 - f4)      (yaw)

The inverse is ``f_i = T/4 + a_i + y_i`` with a roll/pitch part ``a = (a1, -a1, a3, -a3)``
(``a1 = (ty - tx) / 4d``, ``a3 = (tx + ty) / 4d``) and a yaw part ``y = (s, s, -s, -s)``
(``s = tz / 4c``).

Desaturation, in priority order (attitude first, then thrust, then yaw, as PX4 ranks them):

1. roll/pitch: if the roll/pitch spread does not fit between the per-rotor limits, it is
   scaled down (direction kept) until it does;
2. collective thrust: kept if any yaw between zero and the demand lets every rotor fit with
   its roll/pitch part, otherwise moved (up or down) by the least amount that makes it fit:
   thrust is sacrificed for attitude, never the other way round;
3. yaw: the value closest to the demand that fits at that thrust (it is cut, never
   injected or reversed).

Writing ``u = t + s`` (rotors 1, 2) and ``v = t - s`` (rotors 3, 4), rotor ``i`` fits iff
``u`` is in ``[f_min + |a1|, f_max - |a1|]`` and ``v`` in ``[f_min + |a3|, f_max - |a3|]``,
so each step is a clamp to an interval computed in closed form. Every output is inside
``[f_min, f_max]``, a demand the rotors can meet is met exactly, and the result is a
continuous function of the demand (no jumps when saturation begins). The flags
``saturated_roll_pitch`` and ``saturated_yaw`` report what was cut, for the rate loop's
anti-windup.
"""

from __future__ import annotations

import math

from sim_bridge.control.model import ControlModel

__all__ = ["QuadXMixer"]


class QuadXMixer:
    """Allocation for a quad X with sequential desaturation (see module docstring)."""

    __slots__ = (
        "_c",
        "_d",
        "_f_max",
        "_f_min",
        "_inv_4c",
        "_inv_4d",
        "_inv_kf",
        "saturated_roll_pitch",
        "saturated_yaw",
    )

    def __init__(self, model: ControlModel) -> None:
        d = model.arm_length_m / math.sqrt(2.0)
        self._d = d
        self._c = model.torque_to_thrust_m
        self._inv_4d = 1.0 / (4.0 * d)
        self._inv_4c = 1.0 / (4.0 * self._c)
        self._inv_kf = 1.0 / model.thrust_coefficient_n_per_radps2
        self._f_min = 0.0
        self._f_max = math.inf
        self.saturated_roll_pitch = False
        self.saturated_yaw = False

    def set_rotor_limits(self, min_thrust_n: float, max_thrust_n: float) -> None:
        """Per-rotor thrust range (N) the motors can reach now (it follows the voltage)."""
        if not (0.0 <= min_thrust_n < max_thrust_n):
            raise ValueError(
                f"need 0 <= min < max rotor thrust, got {min_thrust_n}, {max_thrust_n}"
            )
        self._f_min = min_thrust_n
        self._f_max = max_thrust_n

    def forward(
        self, f1: float, f2: float, f3: float, f4: float
    ) -> tuple[float, float, float, float]:
        """Rotor thrusts (N) -> (T N, tx, ty, tz N m): the geometry the mixer inverts."""
        d = self._d
        c = self._c
        return (
            f1 + f2 + f3 + f4,
            d * (-f1 + f2 + f3 - f4),
            d * (f1 - f2 + f3 - f4),
            c * (f1 + f2 - f3 - f4),
        )

    def mix_thrusts(
        self, thrust_n: float, tx: float, ty: float, tz: float
    ) -> tuple[float, float, float, float]:
        """Per-rotor thrusts (N), desaturated, each within the rotor limits."""
        # inline clamps throughout: min()/max() calls cost more than the arithmetic here
        f_min = self._f_min
        f_max = self._f_max
        a1 = (ty - tx) * self._inv_4d
        a3 = (tx + ty) * self._inv_4d
        m1 = a1 if a1 >= 0.0 else -a1
        m3 = a3 if a3 >= 0.0 else -a3
        m = m1
        if m3 > m:
            m = m3
        half = 0.5 * (f_max - f_min)
        sat_rp = False
        if m > half:  # 1. roll/pitch alone does not fit: scale it, keep its direction
            k = half / m
            a1 *= k
            a3 *= k
            m1 *= k
            m3 *= k
            sat_rp = True
        t0 = 0.25 * thrust_n
        s0 = tz * self._inv_4c
        if not sat_rp:  # the common case first: the exact allocation fits
            f1 = t0 + a1 + s0
            f2 = t0 - a1 + s0
            f3 = t0 + a3 - s0
            f4 = t0 - a3 - s0
            if (
                f_min <= f1 <= f_max
                and f_min <= f2 <= f_max
                and f_min <= f3 <= f_max
                and f_min <= f4 <= f_max
            ):
                self.saturated_roll_pitch = False
                self.saturated_yaw = False
                return (f1, f2, f3, f4)
        u_lo = f_min + m1
        u_hi = f_max - m1
        v_lo = f_min + m3
        v_hi = f_max - m3
        # yaw may only shrink towards zero, and only as far as leaves some thrust feasible
        if s0 < 0.0:
            s_a = s0
            s_b = 0.0
        else:
            s_a = 0.0
            s_b = s0
        e = 0.5 * (u_lo - v_hi)
        if s_a < e:
            s_a = e
        e = 0.5 * (u_hi - v_lo)
        if s_b > e:
            s_b = e
        # 2. the collective thrusts some yaw in [s_a, s_b] makes feasible: [t_lo, t_hi]
        s = 0.5 * (u_lo - v_lo)
        if s < s_a:
            s = s_a
        elif s > s_b:
            s = s_b
        t_lo = u_lo - s
        if v_lo + s > t_lo:
            t_lo = v_lo + s
        s = 0.5 * (u_hi - v_hi)
        if s < s_a:
            s = s_a
        elif s > s_b:
            s = s_b
        t_hi = u_hi - s
        if v_hi + s < t_hi:
            t_hi = v_hi + s
        t = t0
        if t < t_lo:
            t = t_lo
        elif t > t_hi:
            t = t_hi
        # 3. the yaw closest to the demand that fits at this thrust
        lo = u_lo - t
        if t - v_hi > lo:
            lo = t - v_hi
        if s_a > lo:
            lo = s_a
        hi = u_hi - t
        if t - v_lo < hi:
            hi = t - v_lo
        if s_b < hi:
            hi = s_b
        s = s0
        if s < lo:
            s = lo
        elif s > hi:
            s = hi
        self.saturated_roll_pitch = sat_rp
        self.saturated_yaw = s != s0
        f1 = t + a1 + s
        f2 = t - a1 + s
        f3 = t + a3 - s
        f4 = t - a3 - s
        # rounding can leave a rotor an ulp outside its range
        if f1 < f_min:
            f1 = f_min
        elif f1 > f_max:
            f1 = f_max
        if f2 < f_min:
            f2 = f_min
        elif f2 > f_max:
            f2 = f_max
        if f3 < f_min:
            f3 = f_min
        elif f3 > f_max:
            f3 = f_max
        if f4 < f_min:
            f4 = f_min
        elif f4 > f_max:
            f4 = f_max
        return (f1, f2, f3, f4)

    def mix(
        self, thrust_n: float, tx: float, ty: float, tz: float
    ) -> tuple[float, float, float, float]:
        """Rotor speed commands (rad/s) for collective thrust (N) and body torques (N m)."""
        f1, f2, f3, f4 = self.mix_thrusts(thrust_n, tx, ty, tz)
        ik = self._inv_kf
        return ((f1 * ik) ** 0.5, (f2 * ik) ** 0.5, (f3 * ik) ** 0.5, (f4 * ik) ** 0.5)
