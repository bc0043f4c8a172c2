"""DFG 2D-1 (Schaefer & Turek 1996, Re = 20) through fempic.gas.GasSolver with eps_g = 1.

The steady state of the pressure-correction stepper is the steady Taylor-Hood solution; drag and
lift come from the volume (residual) integral GasSolver.boundary_force, the pressure difference
from point values.  References: /work/shared/reference/paper.md (high-precision values).
"""
import numpy as np
import pytest

from _dfg_mesh import (C_D_REF, C_L_REF, CYLINDER, DP_REF, INLET, MU, OUTLET, RHO, WALLS, dfg_mesh,
                       dfg_numbers, inflow)
from fempic.gas import GasSolver


def steady_dfg(h_far, h_cyl, dt=0.2, tol=1e-6, max_steps=400):
    """March the DFG 2D-1 flow to steady state; returns the solver."""
    mesh, _, ft = dfg_mesh(h_far, h_cyl)
    gas = GasSolver(mesh, ft, rho_g=RHO, mu_g=MU, dt=dt, gravity=(0.0, 0.0),
                    noslip_tags=(WALLS, CYLINDER), pressure_tags={OUTLET: 0.0},
                    velocity_tags={INLET: inflow},
                    petsc_options={"momentum": {"pc_type": "bjacobi", "sub_pc_type": "ilu"}})
    for _ in range(max_steps):
        if gas.step()["du"] < tol:
            return gas
    raise AssertionError(f"DFG 2D-1 not steady after {max_steps} steps")


@pytest.fixture(scope="module")
def dfg():
    # 2857 triangles (h = 0.04 far, 0.005 on the cylinder), about 100 steps of dt = 0.2 s.
    return steady_dfg(0.04, 0.005)


def test_dfg_drag_lift_pressure_difference(dfg):
    c_d, c_l, dp = dfg_numbers(dfg)
    print(f"c_D {c_d:.6f} ({c_d / C_D_REF - 1:+.2e}), c_L {c_l:.6f} ({c_l / C_L_REF - 1:+.2e}), "
          f"dp {dp:.6f} ({dp / DP_REF - 1:+.2e})")
    # Measured on this mesh: c_D -0.09 %, dp -0.47 %, c_L -0.09 %; with h = 0.01 on the
    # cylinder (2093 cells) c_D -0.36 %, dp -0.19 %, c_L +0.6 %, and with h = 0.08 far (756 cells)
    # c_L -14 %.  So 1 % on c_D and dp is about twice this mesh's discretisation error, while a
    # modelling defect (a wrong viscous term or outflow condition) shifts c_D by several per cent.
    assert c_d == pytest.approx(C_D_REF, rel=0.01)
    assert dp == pytest.approx(DP_REF, rel=0.01)
    # Lift is a small difference of large pressure and shear integrals: 10 %.
    assert c_l == pytest.approx(C_L_REF, rel=0.10)


def test_dfg_mass_balance(dfg):
    # Inflow of the parabola: mean velocity 0.2 m/s over 0.41 m.  The outlet flux is the
    # consistent (residual) flux, so it balances the inlet to the pressure solve's tolerance
    # (rtol 1e-8 of a right-hand side of order the flux): 1e-6 relative.
    q_in = dfg.flux(INLET)
    assert q_in == pytest.approx(-2.0 / 3.0 * 0.3 * 0.41, rel=1e-6)
    assert dfg.flux(OUTLET) == pytest.approx(-q_in, rel=1e-6)
    assert abs(dfg.flux(WALLS)) + abs(dfg.flux(CYLINDER)) < 1e-14


def test_dfg_steady_state_is_dt_independent(dfg):
    # The fixed point of the scheme does not depend on dt (pressure correction as a steady
    # iteration): a run at dt = 0.5 s gives the same numbers within 1e-4, the size of the
    # remaining steady-state error (relative change per step < 1e-6, contraction ~0.9/step).
    gas = steady_dfg(0.04, 0.005, dt=0.5, tol=1e-7)
    ref = np.array(dfg_numbers(dfg))
    other = np.array(dfg_numbers(gas))
    assert np.allclose(other, ref, rtol=1e-4), (other, ref)
