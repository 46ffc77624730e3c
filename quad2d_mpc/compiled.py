"""Every numba kernel of the SQP, compiled (or loaded from numba's cache) at once."""

from __future__ import annotations


def warm_up() -> None:
    """Compile or load the dynamics, Riccati and block-solve kernels on tiny problems."""
    from quad2d_mpc import dynamics_kernels
    from quad2d_mpc.qp import block_pdas

    dynamics_kernels.warm_up()
    block_pdas.warm_up()
