"""Backward-facing quasi-static model (CasADi)."""

from optikit.backward.model import BackwardModel, CTRL_ROWS, DATA_ROWS, LOSS_PARTS, OUTPUTS, PARAMETERS
from optikit.backward.result import BackwardResult

__all__ = ["BackwardModel", "BackwardResult", "CTRL_ROWS", "DATA_ROWS", "LOSS_PARTS", "OUTPUTS", "PARAMETERS"]
