"""Torch networks: the CDF baseline (Li et al. 2024) and CDFlow's unified network (conditional CNF + head)."""

from .batch import CDFlowBatch
from .cdf_mlp import CDFConfig, CDFNet, cdf_loss
from .cdflow import CDFlowConfig, CDFlowNet
from .cnf import CNFConfig, ConditionalCNF, MLPDynamics
from .encoding import PositionalEncoding, QueryEncoding, encode_inputs, wrap_angle
from .field_net import DistanceNet
from .losses import LossWeights, field_losses, hessian_frobenius_sq
from .mlp import MLP, Activation, value_and_input_grad
from .ode import odeint
from .targets import expected_distance_and_grad

__all__ = [
    "MLP",
    "Activation",
    "CDFConfig",
    "CDFNet",
    "CDFlowBatch",
    "CDFlowConfig",
    "CDFlowNet",
    "CNFConfig",
    "ConditionalCNF",
    "DistanceNet",
    "LossWeights",
    "MLPDynamics",
    "PositionalEncoding",
    "QueryEncoding",
    "cdf_loss",
    "encode_inputs",
    "expected_distance_and_grad",
    "field_losses",
    "hessian_frobenius_sq",
    "odeint",
    "value_and_input_grad",
    "wrap_angle",
]
