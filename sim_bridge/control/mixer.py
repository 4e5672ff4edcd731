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

Desaturation, in priority order (each step only uses what the previous left):

1. roll/pitch: if the roll/pitch spread does not fit between the per-rotor limits, it is
   scaled down (direction kept) until it does;
2. collective thrust: shifted (up or down) until every rotor fits with its roll/pitch part,
   so thrust is sacrificed for attitude, never the other way round;
3. yaw: clamped to the largest magnitude that still fits without moving thrust again.

Every output is inside ``[f_min, f_max]`` by construction. The flags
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
        f_min = self._f_min
        f_max = self._f_max
        a1 = (ty - tx) * self._inv_4d
        a3 = (tx + ty) * self._inv_4d
        m1 = a1 if a1 >= 0.0 else -a1
        m3 = a3 if a3 >= 0.0 else -a3
        m = max(m3, m1)
        half = 0.5 * (f_max - f_min)
        sat_rp = False
        if m > half:  # 1. roll/pitch alone does not fit: scale it, keep its direction
            k = half / m
            a1 *= k
            a3 *= k
            m1 *= k
            m3 *= k
            m = half
            sat_rp = True
        t = 0.25 * thrust_n  # 2. shift the collective until roll/pitch fits
        lo = f_min + m
        hi = f_max - m
        if t < lo:
            t = lo
        elif t > hi:
            t = hi
        s = tz * self._inv_4c  # 3. yaw gets what is left, thrust stays put
        u1 = f_max - t - m1  # room above rotors 1, 2 / below 3, 4 and vice versa
        u3 = f_max - t - m3
        l1 = t - m1 - f_min
        l3 = t - m3 - f_min
        s_hi = min(l3, u1)
        s_lo = -(min(u3, l1))
        sat_yaw = False
        if s > s_hi:
            s = s_hi
            sat_yaw = True
        elif s < s_lo:
            s = s_lo
            sat_yaw = True
        self.saturated_roll_pitch = sat_rp
        self.saturated_yaw = sat_yaw
        f1 = t + a1 + s
        f2 = t - a1 + s
        f3 = t + a3 - s
        f4 = t - a3 - s
        # rounding can leave a rotor an ulp outside its range
        return (
            f_min if f1 < f_min else (min(f1, f_max)),
            f_min if f2 < f_min else (min(f2, f_max)),
            f_min if f3 < f_min else (min(f3, f_max)),
            f_min if f4 < f_min else (min(f4, f_max)),
        )

    def mix(
        self, thrust_n: float, tx: float, ty: float, tz: float
    ) -> tuple[float, float, float, float]:
        """Rotor speed commands (rad/s) for collective thrust (N) and body torques (N m)."""
        f1, f2, f3, f4 = self.mix_thrusts(thrust_n, tx, ty, tz)
        ik = self._inv_kf
        sq = math.sqrt
        return (sq(f1 * ik), sq(f2 * ik), sq(f3 * ik), sq(f4 * ik))
