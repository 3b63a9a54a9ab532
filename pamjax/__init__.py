"""pamjax: a differentiable JAX simulator of a pneumatic-muscle parallel manipulator and its POARC.

The public surface is re-exported here; implementation lives in modules named after the paper's
concepts (kinematics, dynamics, muscle, pneumatics, plant, sensors, controllers, reference,
simulate, metrics, uncertainty, logs). Tuning and fitting live in ``pamjax.tuning`` (the folder tuning/).
"""

from . import (  # noqa: E402  (they build on the names above)
    controllers,
    dynamics,
    errors,
    inputs,
    kinematics,
    logs,
    metrics,
    muscle,
    params,
    plant,
    pneumatics,
    reference,
    sensors,
    studies,
    uncertainty,
    unmodelled,
)
from .controllers import (
    ARC,
    PID,
    POARC,
    SMC,
    Measurement,
    OpenLoop,
    OpenLoopGains,
    PIDGains,
    POARCGains,
    default_arc_gains,
    default_pid_gains,
    default_poarc_gains,
    default_smc_gains,
)
from .divergence import Divergence
from .errors import InputError
from .metrics import metrics as compute_metrics
from .params import EFFECTS, ParameterError, Rig, nominal_rig, realistic_rig, with_overrides
from .plant import PlantState, SimConfig
from .reference import Samples, Sinusoid, SmoothStep, paper_sine, paper_step
from .simulate import Scenario, Trace, simulate

__all__ = [
    "ARC",
    "POARC",
    "POARCGains",
    "SMC",
    "default_arc_gains",
    "default_poarc_gains",
    "default_smc_gains",
    "PID",
    "Measurement",
    "OpenLoop",
    "OpenLoopGains",
    "PIDGains",
    "Divergence",
    "InputError",
    "ParameterError",
    "PlantState",
    "Rig",
    "Samples",
    "Scenario",
    "SimConfig",
    "Sinusoid",
    "SmoothStep",
    "Trace",
    "compute_metrics",
    "default_pid_gains",
    "nominal_rig",
    "realistic_rig",
    "EFFECTS",
    "paper_sine",
    "paper_step",
    "simulate",
    "with_overrides",
    "controllers",
    "dynamics",
    "errors",
    "inputs",
    "kinematics",
    "metrics",
    "muscle",
    "params",
    "plant",
    "pneumatics",
    "reference",
    "sensors",
    "studies",
    "logs",
    "uncertainty",
    "unmodelled",
]
