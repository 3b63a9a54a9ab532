"""Controllers with the optax-shaped ``init`` / ``step`` interface (see :mod:`.common`)."""

from .arc import (
    ARC,
    SMC,
    ARCDiagnostics,
    ARCGains,
    ARCState,
    SMCDiagnostics,
    SMCGains,
    SMCState,
    default_arc_gains,
    default_smc_gains,
)
from .common import (
    Controller,
    FilterState,
    Measurement,
    NoDiagnostics,
    filter_init,
    filter_update,
    pressure_estimate,
    project,
    saturate,
)
from .poarc import POARC, POARCDiagnostics, POARCGains, POARCState, default_poarc_gains
from .simple import PID, OpenLoop, OpenLoopGains, PIDDiagnostics, PIDGains, default_pid_gains
from .siso import SisoTerms, coupling_prior, flow_gain, siso_terms

# The controllers with gains, by their ``name`` field: what the command's --controller chooses
# from and what pamjax.inputs builds (open-loop, which plays given commands, is built apart).
FEEDBACK = {
    c.name: (c, defaults)
    for c, defaults in (
        (POARC(), default_poarc_gains),
        (POARC(name="poarc-aw", antiwindup=True), default_poarc_gains),
        (ARC(), default_arc_gains),
        (SMC(), default_smc_gains),
        (PID(), default_pid_gains),
    )
}

__all__ = [
    "FEEDBACK",
    "ARC",
    "OpenLoop",
    "PID",
    "POARC",
    "SMC",
    "ARCDiagnostics",
    "ARCGains",
    "Controller",
    "NoDiagnostics",
    "PIDDiagnostics",
    "POARCDiagnostics",
    "SMCDiagnostics",
    "pressure_estimate",
    "ARCState",
    "OpenLoopGains",
    "PIDGains",
    "POARCGains",
    "POARCState",
    "SMCGains",
    "SMCState",
    "default_arc_gains",
    "default_pid_gains",
    "default_poarc_gains",
    "default_smc_gains",
    "FilterState",
    "Measurement",
    "SisoTerms",
    "coupling_prior",
    "filter_init",
    "filter_update",
    "flow_gain",
    "project",
    "saturate",
    "siso_terms",
]
