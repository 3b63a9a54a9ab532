"""Controllers with the optax-shaped ``init`` / ``step`` interface (see :mod:`.common`)."""

from .common import FilterState, Measurement, filter_init, filter_update, project, saturate
from .simple import PID, OpenLoop, OpenLoopGains, PIDGains, default_pid_gains
from .poarc import POARC, POARCGains, POARCState, default_poarc_gains
from .siso import SisoTerms, coupling_prior, flow_gain, siso_terms
from .arc import ARC, SMC, ARCGains, ARCState, SMCGains, SMCState, default_arc_gains, default_smc_gains
