"""Disturbance service of motor B: load models (spring-damper, constant, periodic) step object and node."""

from services.disturbance.core import ConstantForce as ConstantForce
from services.disturbance.core import DisturbanceConfig as DisturbanceConfig
from services.disturbance.core import DisturbanceService as DisturbanceService
from services.disturbance.core import LoadModel as LoadModel
from services.disturbance.core import PeriodicForce as PeriodicForce
from services.disturbance.core import SpringDamper as SpringDamper
