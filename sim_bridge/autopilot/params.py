"""The parameter protocol's store: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET.

Values are kept typed (float or int). On the wire a PARAM_VALUE carries a float: PX4
encodes integer parameters *bytewise* (the int32's bits reinterpreted as a float32, and
says so with MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), ArduPilot *casts* them to
float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST). The store does both, chosen by the
personality.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Literal

__all__ = ["MAV_PARAM_TYPE_INT32", "MAV_PARAM_TYPE_REAL32", "Param", "ParamStore"]

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

Encoding = Literal["bytewise", "cast"]


@dataclass(slots=True)
class Param:
    name: str
    value: float | int
    is_int: bool
    minimum: float = -math.inf
    maximum: float = math.inf


class ParamStore:
    def __init__(self, params: list[Param], encoding: Encoding) -> None:
        for p in params:
            if len(p.name) > 16:
                raise ValueError(f"parameter name longer than 16 characters: {p.name}")
        self._params = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.encoding: Encoding = encoding

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def get(self, name: str) -> float | int:
        return self._params[name].value

    def index(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str | None:
        return self._order[index] if 0 <= index < len(self._order) else None

    def wire(self, name: str) -> tuple[float, int]:
        """(param_value float, param_type) as a PARAM_VALUE carries it."""
        p = self._params[name]
        if not p.is_int:
            return float(p.value), MAV_PARAM_TYPE_REAL32
        if self.encoding == "bytewise":
            raw = struct.pack("<i", int(p.value))
            return float(struct.unpack("<f", raw)[0]), MAV_PARAM_TYPE_INT32
        return float(p.value), MAV_PARAM_TYPE_INT32

    def set_from_wire(self, name: str, value: float, param_type: int) -> bool:
        """PARAM_SET. False (and nothing changes) for an unknown name or a bad value."""
        p = self._params.get(name)
        if p is None:
            return False
        if p.is_int:
            if param_type in (MAV_PARAM_TYPE_INT32, 5, 4, 3, 2, 1) and self.encoding == "bytewise":
                v: float | int = struct.unpack("<i", struct.pack("<f", value))[0]
            else:
                if not math.isfinite(value):
                    return False
                v = round(value)
        else:
            if not math.isfinite(value):
                return False
            v = float(value)
        if not p.minimum <= v <= p.maximum:
            return False
        p.value = v
        return True
