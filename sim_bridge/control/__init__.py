"""The PX4-style multicopter cascade (pure): position -> velocity -> acceleration ->
attitude -> body rates -> torques -> quad-X mixer. See :mod:`sim_bridge.control.cascade`."""

from sim_bridge.control.attitude import AttitudeController, attitude_from_thrust
from sim_bridge.control.cascade import MulticopterController
from sim_bridge.control.config import (
    AttitudeGains,
    ControllerConfig,
    PositionGains,
    RateGains,
    ThrustLimits,
    VelocityGains,
)
from sim_bridge.control.mixer import QuadXMixer
from sim_bridge.control.model import ControlModel
from sim_bridge.control.position import AxisMode, PositionController
from sim_bridge.control.rate import RateController

__all__ = [
    "AttitudeController",
    "AttitudeGains",
    "AxisMode",
    "ControlModel",
    "ControllerConfig",
    "MulticopterController",
    "PositionController",
    "PositionGains",
    "QuadXMixer",
    "RateController",
    "RateGains",
    "ThrustLimits",
    "VelocityGains",
    "attitude_from_thrust",
]
