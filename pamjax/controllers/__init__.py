"""Controllers with the optax-shaped ``init`` / ``step`` interface (see :mod:`.common`)."""

from .arc import ARC, SMC, ARCGains, ARCState, SMCGains, SMCState, default_arc_gains, default_smc_gains
from .common import FilterState, Measurement, filter_init, filter_update, project, saturate
from .poarc import POARC, POARCGains, POARCState, default_poarc_gains
from .simple import PID, OpenLoop, OpenLoopGains, PIDGains, default_pid_gains
from .siso import SisoTerms, coupling_prior, flow_gain, siso_terms

__all__ = [
    "ARC",
    "OpenLoop",
    "PID",
    "POARC",
    "SMC",
    "ARCGains",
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
