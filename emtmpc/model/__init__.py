"""The EMT vehicle model (paper §2): components, longitudinal dynamics, one vectorised evaluation."""

from emtmpc.model.components import Battery, Engine, Machine, Planetary
from emtmpc.model.emt import EMTModel, OperatingPoint, decision_grid, reasons
from emtmpc.model.longitudinal import Longitudinal

__all__ = [
           "Battery",
           "EMTModel",
           "Engine",
           "Longitudinal",
           "Machine",
           "OperatingPoint",
           "Planetary",
           "decision_grid",
           "reasons",
]
