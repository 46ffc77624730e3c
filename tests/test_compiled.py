"""The numba kernels' warm-up covers every argument type the SQP calls them with."""

import subprocess
import sys

SCRIPT = r"""
import numpy as np
from numba.core.registry import CPUDispatcher

from quad2d_mpc import dynamics_kernels, newton
from quad2d_mpc.closed_loop import run_closed_loop
from quad2d_mpc.compiled import warm_up
from quad2d_mpc.mpc import MPCConfig, MPCController
from quad2d_mpc.planner import PlanConfig, plan_loop
from quad2d_mpc.qp import block_pdas
from quad2d_sim.model import QuadrotorParams
from quad2d_sim.simulation import disturbance_schedule

kernels = {
    f"{m.__name__}.{name}": f
    for m in (dynamics_kernels, newton, block_pdas)
    for name, f in vars(m).items()
    if isinstance(f, CPUDispatcher)
}
warm_up()
before = {name: len(f.signatures) for name, f in kernels.items()}
for mode in ("sqp", "rti"):
    controller = MPCController(QuadrotorParams(), MPCConfig(mode=mode))
    run_closed_loop(controller, np.zeros(6), 40, disturbance_schedule(40, 3))
for solver in ("active-set", "piqp-persistent", "osqp"):
    plan_loop(PlanConfig(horizon=30, solver=solver))
after = {name: len(f.signatures) for name, f in kernels.items()}
grown = {name: (before[name], n) for name, n in after.items() if n != before[name]}
print(sorted(kernels))
assert not grown, f"compiled after warm_up (a tick would pay for it): {grown}"
"""


def test_warm_up_compiles_every_signature_a_tick_or_a_plan_uses():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "dynamics_kernels.euler_residuals" in out.stdout  # the kernels were found
