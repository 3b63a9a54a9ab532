"""Where a closed-loop control step spends its time: plant period, controller step, sensors.

``python -m experiments.step_breakdown [BATCH] [--gradient-path]`` (default 1024, the exact
``pwm`` path) times each part alone, forward and reverse, N periods in one jitted loop
(:func:`pamjax.bench.step_breakdown`, the stage ``pamjax bench`` runs at the tuner's batch on its
gradient path), and prints microseconds per sample and period. The parts are timed separately,
so their sum is only close to the full step (the full step also stores the trace and checks
divergence).
"""

from __future__ import annotations

import sys

import jax

jax.config.update("jax_enable_x64", True)

from pamjax.bench import step_breakdown  # noqa: E402
from pamjax.plant import SimConfig  # noqa: E402
from pamjax.tuning.session import GRADIENT_SUBSTEPS  # noqa: E402

N = 50


def main(batch: int = 1024, gradient_path: bool = False) -> list[dict]:
    config = SimConfig(valve_mode="average", smooth=True, substeps=GRADIENT_SUBSTEPS) if gradient_path else SimConfig()
    return step_breakdown(batch, N, config)


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--gradient-path"]
    main(int(args[0]) if args else 1024, "--gradient-path" in sys.argv)
