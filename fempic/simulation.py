"""The MP-PIC time loop: parcels two-way coupled to the volume-averaged gas.

One step, dt, in the order the data flows (paper eqs 1-9):

1. **mesh -> parcels**: gas velocity v_g (P2), the gradient of the gas pressure p (P1; fempic's
   p is the gauge pressure above the ambient hydrostatic one, so gravity on the parcels is
   reduced by buoyancy, g (1 - rho_g/rho_p), and the gas has no gravity term) and the gas
   fraction eps_g, evaluated at every parcel from the cell it is in;
2. **drag** D_p (eqs 5-8) on the slip |v_g - v_p|;
3. **predictor** (eq 4 without the stress): backward Euler in the drag,
   v* = (v + dt (D v_g + g' - grad p / rho_p)) / (1 + D dt); the implicit drag coefficient
   beta = sum m_p D / V and the particle momentum sum m_p D v* / V are deposited, so that the
   gas feels -beta (v_g^{n+1} - v_p): drag implicit on both sides (the deferred-correction
   form -beta (v^{n+1} - v^n) - F_p leaves the gas velocity modes that the P1 deposit cannot
   see undamped, and in a dense bed they grow without bound; docs/coupling.md).  For a uniform
   gas velocity the two sides are equal and opposite to round-off; otherwise they differ by
   the P2 -> parcel -> P1 interpolation, O(h^2).
   Collision damping (eq. 3's right-hand side, fempic.models.damping; on in the shipped cases)
   relaxes v* towards the local mass-averaged particle velocity here, with the local mean
   square fluctuation for the estimated collision time.
   Optional model extension (``walls.mu_w`` > 0, fempic.models.wall_friction): Coulomb friction against
   the front and back walls of the quasi-2D gap acts on v* here, before the move, with the
   previous step's granular pressure phi, so that a parcel it holds does not move; with
   ``walls.wall_stress = "column"`` the column load (fempic.models.wall_friction, J1-J2) is
   updated here, and with ``frictional.wall_stress = "column"`` it also bounds the normal
   stress on the channel's walls in the frictional solve of step 6 (eq. C4);
4. **move and walls**: x* = x + dt v*, reflections with r_n, r_t, exits counted, migration;
5. **feed**: the silo tops up the feed band, with no more parcels than have left;
6. **packing** (eq 9's gradient, implicit): the predicted, filtered eps* is projected (with
   ``packing.eps_sub`` > 0 plus the unfiltered deposit's excess above eps_sub, so that a clump
   below the filter scale is seen: fempic.models.stress.sub_filter_target), the
   implicit granular-pressure equation (fempic.models.stress, phi = 0 on the open orifice) gives
   phi = tau_p(eps^{n+1}); each parcel's velocity gets du = -dt grad(phi) / ((1 + D dt) rho_p
   eps_p) and its position moves by dt du, the same du: the velocity a parcel keeps is the
   one it moved with (a displacement that differs from the velocity leaves a still bed with a
   stored velocity; docs/coupling.md).
   Optional model extension (``frictional.model = "schaeffer"``, ``"coulomb"`` or
   ``"mu_i"``, fempic.models.frictional and fempic.models.rheology): the frictional shear
   stress of the dense bed, mu_y phi at yield with this step's phi (Coulomb: mu_y =
   sin(phi_f); mu(I): mu_s, plus its rate-dependent viscosity), implicit vector solves on P1
   for the mass-averaged particle velocity (regularised: one; the others:
   augmented-Lagrangian iterations); its FLIP increment
   dv acts on the packed velocity here.  After the packing, not before the move: the
   packing's correction is a potential flow, isotropic and frictionless, so applied after the
   friction it would undo the rigidity of a region below yield (docs/models.md, "Where in the
   step").  With ``frictional.balance_it`` > 1 the two are iterated to one balance
   (fempic.models.balance: the packing sees the friction's volume change, the friction
   yields at the resulting phi); either way the parcels move once, by dt times the sum of
   both corrections;
7. **parcels -> mesh**: eps_p, so eps_g = 1 - eps_p, and the particle volume flux eps_p v_p,
   whose divergence is d(eps_g)/dt in the gas continuity equation;
8. **gas step** (fempic.gas), without convection: in the dense regime the gas inertia
   rho_g v^2 / L is ~1e-4 of the drag beta v;
9. **accounting**: injected = inside + exited, in parcels and in kg, checked every step.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from fempic.case import Case
from fempic.errors import MassBalanceError
from fempic.fem.geometry import TAGS, create_domain
from fempic.fem.interpolation import Interpolator
from fempic.fem.locate import CellGeometry, Locator
from fempic.gas import GasSolver
from fempic.health import SolverHealth
from fempic.models.balance import JointBalance
from fempic.models.wall_friction import ColumnLoad, lock_check
from fempic.observe.observables import obstacle_mask
from fempic.particles.feed import SiloFeed
from fempic.particles.fill import Lattice
from fempic.particles.migration import migrate
from fempic.particles.outlet import Discharge
from fempic.particles.parcels import Parcels
from fempic.registry import family

__all__ = ["Simulation", "Ledger", "MassBalanceError", "G", "coupled_gas_solver"]

G = 9.81
#: steps between sorts of the parcels by cell: the per-parcel loops then read the cell and node
#: arrays in order (1.5-1.8x faster gathers and tracking at 1e6 parcels; a sort costs about
#: two steps' gathers)
SORT_EVERY = 20


def coupled_gas_solver(case: Case, domain, boundaries, present_tags) -> GasSolver:
    """The gas solver of the coupled step: gauge pressure above ambient hydrostatics (no gravity
    term), the particle volume flux in the continuity equation, drag implicit on both sides,
    no convection (docs/coupling.md); boundaries from the outlet model, PETSc options from
    [solver]."""
    bnd = boundaries
    return GasSolver(
        domain.mesh, domain.facet_tags, rho_g=case.gas.density, mu_g=case.gas.viscosity,
        dt=case.time.dt, gravity=(0.0,) * domain.mesh.geometry.dim,
        noslip_tags=tuple(t for t in bnd["noslip"] if t in present_tags),
        pressure_tags=bnd["pressure"], velocity_tags=bnd["velocity"],
        particle_flux=True, implicit_drag=True, convection=False,
        petsc_options={k: getattr(case.solver, k) for k in ("momentum", "pressure",
                                                             "correction")})


@dataclass
class Ledger:
    """Mass accounting of the parcels, global over ranks (counts exact, masses in kg)."""
    injected_n: int = 0
    injected_kg: float = 0.0
    exited_n: int = 0
    exited_kg: float = 0.0

    def inject(self, n, kg):
        self.injected_n += int(n)
        self.injected_kg += float(kg)

    def exit(self, n, kg):
        self.exited_n += int(n)
        self.exited_kg += float(kg)

    def check(self, inside_n, inside_kg, where):
        lost_n = self.injected_n - inside_n - self.exited_n
        lost_kg = self.injected_kg - inside_kg - self.exited_kg
        if lost_n != 0 or abs(lost_kg) > 1e-9 * max(self.injected_kg, 1e-30):
            raise MassBalanceError(
                f"mass balance broken at {where}: injected {self.injected_n} parcels "
                f"({self.injected_kg:.9g} kg) != inside {inside_n} ({inside_kg:.9g} kg) + exited "
                f"{self.exited_n} ({self.exited_kg:.9g} kg)")
        return lost_n, lost_kg


class Simulation:
    """A case, meshed, with its gas solver, parcels and sub-models; `step()` advances dt."""

    def __init__(self, case: Case, comm=MPI.COMM_WORLD, domain=None):
        t0 = _time.perf_counter()
        self.case, self.comm = case, comm
        # seconds per phase; gas = gas_assemble + gas_solve (+ small bookkeeping)
        self.timing = {"setup": 0.0, "gas": 0.0, "gas_assemble": 0.0, "gas_solve": 0.0,
                       "parcels": 0.0, "coupling": 0.0, "io": 0.0}
        geo, par = case.geometry, case.particles
        self.dt = case.time.dt
        self.t = 0.0
        self.nstep = 0
        self.domain = domain if domain is not None else create_domain(case, comm)
        mesh = self.domain.mesh
        self.gdim = mesh.geometry.dim
        self.depth = geo.depth if self.gdim == 2 else None
        self.outlet = family("outlet").create(case.outlet)
        bnd = self.outlet.boundaries(TAGS, self.gdim)
        present = set(np.unique(self.domain.facet_tags.values).tolist())
        present = set().union(*comm.allgather(present))
        self.boundaries = bnd
        solver = case.solver
        self.gas = coupled_gas_solver(case, self.domain, bnd, present)
        self.cg = CellGeometry(mesh, self.domain.facet_tags)
        self.locator = Locator(self.cg)
        self.interp = Interpolator(self.cg)
        self.proj = family("projection").create(case.projection, mesh=mesh, Q1=self.gas.Q,
                                                depth=self.depth, cg=self.cg,
                                                petsc_options=solver.filter)
        self.drag = family("drag").create(case.drag)
        self.stress = family("stress").create(case.stress, eps_cp=par.eps_cp)
        self.packing = family("packing").create(
            case.packing, stress=self.stress, V=self.gas.Q, rho_p=par.density,
            facet_tags=self.domain.facet_tags, open_tags=bnd["packing_open"],
            petsc_options=solver.packing)
        self.damping = family("damping").create(case.damping, eps_cp=par.eps_cp,
                                                d=par.diameter)
        self.frictional = family("frictional").create(
            case.frictional, proj=self.proj, facet_tags=self.domain.facet_tags, tags=TAGS,
            interp=self.interp, stress=self.stress, petsc_options=solver.frictional,
            diameter=case.particles.diameter, rho_p=case.particles.density)
        self.balance = (JointBalance(self.packing, self.frictional, self.proj, self.interp,
                                     self.frictional.balance_it, self.frictional.balance_tol)
                        if self.frictional.active else None)
        # The silo above the inlet is full: parcels pushed up meet material, so for the parcels
        # the inlet is a wall (the gas sees ambient pressure there); they leave only below.
        self.walls = family("walls").create(case.walls, wall_tags=bnd["particle_walls"],
                                            exit_tags=bnd["particle_exits"], depth=self.depth)
        self.friction = self.walls.side_friction
        self.g_eff = np.zeros(self.gdim)
        self.g_eff[1] = -G * (1.0 - case.gas.density / par.density)
        self.parcels = Parcels(self.gdim, extra={"D": 1}, comm=comm)
        self.ledger = Ledger()
        self.area = geo.width * geo.depth
        self.discharge = Discharge(self.area)
        d = par.diameter
        self.v_parcel = math.pi / 6.0 * d ** 3 * par.per_parcel
        self.m_parcel = par.density * self.v_parcel
        self.feed = SiloFeed((-geo.width / 2, geo.width / 2),
                             (geo.height, geo.height + geo.feed_height), geo.depth,
                             par.eps_feed, self.v_parcel, max(case.mesh.size, 2 * d), self.gdim,
                             np.random.default_rng(par.seed + 1))
        self.feed_comm = self._feed_group()
        # what the run reports about its own set-up (summary.json "notes"), and the column
        # load when the walls press with no more than it (walls.wall_stress = column)
        self.notes, self.column_load, self._wall_points = [], None, None
        fr = self.friction
        if fr is not None and fr.active and fr.wall_stress == "column":
            h = fr.column_bin or case.mesh.size
            cl = ColumnLoad((-geo.width / 2, geo.width / 2),
                            (-geo.outlet_height, geo.height + geo.feed_height), h, h,
                            self.depth, fr.mu_w, fr.janssen_k, par.density, -self.g_eff[1],
                            comm=comm, eps_contact=fr.eps_contact)
            # a bin the obstacle touches: any of 5 x 5 points in it inside the obstacle
            X, Y = cl.bin_centres()
            off = (np.arange(5) - 2) / 5.0
            cl.solid = np.any([obstacle_mask(X + a * cl.dx, Y + b * cl.dy, case.obstacle)
                               for a in off for b in off], axis=0)
            self.column_load = cl
            # the frictional solve's channel walls press with it too (frictional.wall_stress)
            if getattr(self.frictional, "wall_stress", "phi") == "column":
                self._wall_points = self.frictional.wall_points()
        elif fr is not None and fr.active:
            msg = lock_check(self.stress.tau, par.density, G, self.depth, fr.mu_w, par.eps_cp,
                             par.eps_feed, fr.janssen_k)
            if msg:
                self.notes.append(msg)
        self.phi = None
        self.fed = 0          # parcels fed by the silo so far (global)
        self._lam = None      # (positions array, their barycentric coordinates)
        self.filtered = self.proj.length > 0
        self.stats = {"wall_hits": 0, "reverted": 0, "migrated": 0, "packing_iterations": 0,
                      "frictional_iterations": 0, "balance_iterations": 0, "feed_replaced": 0}
        self.health = SolverHealth()
        # this rank's migration traffic (benchmarks/scaling.py): parcels sent and received
        self.traffic = {"parcels_sent": 0, "parcels_received": 0}
        self._fill()
        self.deposit_eps()
        self.gas.roll_eps_g()
        self.timing["setup"] = _time.perf_counter() - t0

    def _feed_group(self):
        """The ranks whose owned cells reach into the feed band (their bounding boxes do), as
        a communicator: they make the silo's new parcels and place them among themselves;
        None on the other ranks."""
        f, own = self.feed, self.cg.X[:self.cg.n_owned].reshape(-1, self.gdim)
        pad = 1e-9 * (f.x1 - f.x0)
        touches = bool(len(own)) and own[:, 1].max() >= f.y0 - pad and \
            own[:, 1].min() <= f.y1 + pad
        group = self.comm.Split(0 if touches else MPI.UNDEFINED, self.comm.rank)
        return group if touches else None

    # -- initial state ---------------------------------------------------------------------
    def _fill(self):
        """The initial bed: the jittered lattice at eps_init over the whole fluid
        (fempic.particles.fill), each rank making the points in its own cells, so that the bed
        is the same parcel set on any number of ranks.  A point no rank's cells hold (in the
        obstacle, outside the channel) is not a parcel."""
        geo, par = self.case.geometry, self.case.particles
        span = [(-geo.width / 2, geo.width / 2),
                (-geo.outlet_height, geo.height + geo.feed_height)]
        if self.gdim == 2:
            s = math.sqrt(self.v_parcel / (par.eps_init * geo.depth))
        else:
            s = (self.v_parcel / par.eps_init) ** (1.0 / 3.0)
            span.append((0.0, geo.depth))
        lattice = Lattice(span, s, par.seed)
        own = self.cg.X[:self.cg.n_owned].reshape(-1, self.gdim)
        k, x = np.zeros(0, np.int64), np.zeros((0, self.gdim))
        if len(own):
            k, x = lattice.points(list(zip(own.min(axis=0), own.max(axis=0))))
        cells = self.locator.locate(x, None)
        owned = (cells >= 0) & (cells < self.cg.n_owned)
        sure = np.zeros(len(x), bool)
        idx = np.flatnonzero(owned)
        sure[idx] = (self.locator.barycentric(x[idx], cells[idx]).min(axis=1) > self.EDGE)
        # a point in a ghost cell or within EDGE of a facet may be in two ranks' cells: those
        # few points are shared, and each goes to the lowest rank whose owned cell holds it
        shared = (cells >= 0) & ~sure
        k_pool, i_pool = np.unique(np.concatenate(self.comm.allgather(k[shared])),
                                   return_index=True)
        x_pool = np.concatenate(self.comm.allgather(x[shared])).reshape(-1, self.gdim)[i_pool]
        sure &= ~np.isin(k, k_pool)
        self._add_placed(x[sure], np.zeros((int(sure.sum()), self.gdim)), cells[sure])
        self._place(x_pool, np.zeros_like(x_pool), self.comm, count_unplaced_as_outside=True)

    #: a point whose smallest barycentric coordinate in its cell is above EDGE is in no other
    #: cell (the location tolerance is fempic.fem.locate.TOL = 1e-12)
    EDGE = 1e-6

    def _claim(self, x, comm):
        """Points known identically on every rank of comm: each one's owner, the lowest rank of
        comm whose owned cell holds it.  Returns (mine, cells, nobody): this rank's share, the
        local cells, and the points no rank of comm holds."""
        cells = self.locator.locate(x, None)
        owned = (cells >= 0) & (cells < self.cg.n_owned)
        claim = np.where(owned, comm.rank, comm.size).astype(np.int32)
        best = np.empty_like(claim)
        comm.Allreduce(claim, best, op=MPI.MIN)
        return best == comm.rank, cells, best == comm.size

    def _add_placed(self, x, v, cells):
        """Add parcels already placed in this rank's owned cells, and book them (all ranks
        call it); returns the number added over all ranks."""
        par = self.case.particles
        new = self.parcels.empty_like()
        new.add(x, v, par.diameter, par.density, par.per_parcel,
                cell=np.asarray(cells, np.int32))
        n_new, kg = self.comm.allreduce(len(new)), self.comm.allreduce(float(new.mass().sum()))
        self.ledger.inject(n_new, kg)
        self.parcels.extend(new)
        return n_new

    def _place(self, x, v, comm, count_unplaced_as_outside=False):
        """Parcels at x with velocities v, known identically on every rank of comm (None on a
        rank outside it): each goes to the lowest rank of comm whose owned cell holds it, and
        is booked; all ranks of self.comm call this.  A point that no cell holds is not a
        parcel with count_unplaced_as_outside; otherwise it lies within round-off of a wall or
        of the inlet (a fed parcel): it is moved 1e-6, then 1e-4, then 1e-2 of its distance
        towards the feed band's centre and placed again, and one still unplaced is a
        MassBalanceError.  Returns the number of parcels added (over all ranks)."""
        keep_x, keep_v, keep_c = [], [], []
        left, replaced = 0, 0
        if comm is not None:
            for attempt in range(4):
                mine, cells, nobody = self._claim(x, comm)
                keep_x.append(x[mine])
                keep_v.append(v[mine])
                keep_c.append(cells[mine])
                if attempt:
                    replaced += int(len(x) - nobody.sum())
                left = int(nobody.sum())
                if not left or count_unplaced_as_outside or attempt == 3:
                    break
                x = self.feed.pull_inside(x[nobody], 1e-6 * 100.0 ** attempt)
                v = v[nobody]
        counts = np.array([0 if count_unplaced_as_outside else left, replaced], dtype=np.int64)
        self.comm.Allreduce(MPI.IN_PLACE, counts, op=MPI.MAX)
        left, replaced = (int(c) for c in counts)
        if left:
            raise MassBalanceError(f"{left} fed parcels were placed outside the domain (and "
                                   "still after moving them towards the feed band's centre)")
        self.stats["feed_replaced"] += replaced
        g = self.gdim
        cat = (lambda a, shape: np.concatenate(a) if a else np.zeros(shape))
        return self._add_placed(cat(keep_x, (0, g)), cat(keep_v, (0, g)),
                                cat(keep_c, (0,)).astype(np.int32))

    def reset_parcels(self, x, v, count_unclaimed_as_outside=False):
        """Replace all parcels by new ones at x with velocities v (given on rank 0 or spread
        over ranks), with the case's particle properties; the ledger starts again from them
        (for verification set-ups: a single bead, a bed of a chosen height).  Returns the
        number of parcels now in the domain."""
        self.parcels.remove(np.ones(len(self.parcels), dtype=bool))
        self.ledger = Ledger()
        self.discharge = Discharge(self.area)
        self.fed = 0
        self.phi = None
        self.frictional.reset()
        n = self._inject(np.asarray(x, float).reshape(-1, self.gdim),
                         np.asarray(v, float).reshape(-1, self.gdim), count_unclaimed_as_outside)
        self.deposit_eps()
        self.gas.roll_eps_g()
        return n

    def _inject(self, x, v, count_unclaimed_as_outside=False):
        """Add parcels at x (any rank; shared with every rank, then each taken by the rank
        owning its cell: `_place`), and book them."""
        xa = np.concatenate(self.comm.allgather(np.asarray(x, float))).reshape(-1, self.gdim)
        va = np.concatenate(self.comm.allgather(np.asarray(v, float))).reshape(-1, self.gdim)
        return self._place(xa, va, self.comm, count_unclaimed_as_outside)

    # -- checkpoints -----------------------------------------------------------------------
    def state(self) -> dict:
        """This rank's whole state as named numpy arrays: everything the next step reads
        (parcels, gas fields, the packing's and the frictional stress's warm starts, eps_p,
        the feed's carry and random generator, the ledger, the discharge record, the step
        count).  With `load_state` on a Simulation of the same case, mesh and rank count, the
        steps that follow are those of the run it was taken from, bit for bit."""
        out = {}
        for part in (self.parcels, self.gas, self.packing, self.frictional, self.feed,
                     self.discharge, self.health):
            out.update(part.state())
        out.update({
            "sim.t": np.array(self.t), "sim.nstep": np.array(self.nstep),
            "sim.fed": np.array(self.fed),
            "sim.eps_p": self.eps_p.x.array, "sim.phi_set": np.array(self.phi is not None),
            "sim.ledger": np.array([self.ledger.injected_n, self.ledger.injected_kg,
                                    self.ledger.exited_n, self.ledger.exited_kg]),
            "sim.stats": np.array([self.stats[k] for k in sorted(self.stats)], dtype=float),
        })
        return out

    def load_state(self, state) -> None:
        """The state of `state()` (taken on the same rank of a run of the same case)."""
        for part in (self.parcels, self.gas, self.packing, self.frictional, self.feed,
                     self.discharge, self.health):
            part.load_state(state)
        self.t, self.nstep, self.fed = (float(state["sim.t"]), int(state["sim.nstep"]),
                                        int(state["sim.fed"]))
        self.eps_p.x.array[:] = state["sim.eps_p"]
        self.phi = self.packing.phi if bool(state["sim.phi_set"]) else None
        n_in, kg_in, n_out, kg_out = state["sim.ledger"]
        self.ledger = Ledger(int(n_in), float(kg_in), int(n_out), float(kg_out))
        for k, v in zip(sorted(self.stats), state["sim.stats"]):
            self.stats[k] = int(v)
        self._lam = None

    # -- coupling fields -------------------------------------------------------------------
    def deposit_eps(self, raw=None):
        """eps_p of the parcels onto P1 (filtered); the gas gets eps_g = 1 - eps_p.  raw: the
        unfiltered deposit of the same parcels when the caller has it (it is filtered, not
        deposited again)."""
        eps = self.proj.eps_p(self.parcels, lam=self.barycentric()) if raw is None else \
            self.proj.filter(raw)
        return self._set_eps(eps)

    def _set_eps(self, eps):
        """eps_p (a P1 Function) becomes the step's; the gas gets eps_g = 1 - eps_p."""
        self.eps_p = eps
        self.gas.set_coupling(eps_g=1.0 - np.minimum(eps.x.array, 0.999))
        return eps

    def _local_velocity_statistics(self, v, lam):
        """At each parcel: the local mass-averaged particle velocity v_bar and the mean square
        fluctuation <|v - v_bar|^2> (both deposited on P1 with the parcel masses, then
        interpolated back), for collision damping (fempic.models.damping)."""
        p = self.parcels
        m = p.mass()
        rho, mom = self.proj.deposit_fields([m, m[:, None] * v], p, lam=lam)
        mm = np.maximum(self.interp.value(rho, p.cell, lam), 1e-300)
        v_bar = self.interp.value(mom, p.cell, lam) / mm[:, None]
        dev2 = np.sum((v - v_bar) ** 2, axis=1)
        u_sqr = self.interp.value(self.proj.deposit(m * dev2, p, lam=lam), p.cell, lam) / mm
        return v_bar, u_sqr

    def barycentric(self):
        """The parcels' barycentric coordinates in their cells, computed once per set of
        positions (every move, feed or migration makes new position arrays)."""
        p = self.parcels
        if self._lam is None or self._lam[0] is not p.x or len(self._lam[1]) != len(p):
            self._lam = (p.x, self.locator.barycentric(p.x, p.cell))
        return self._lam[1]

    def _gas_at_parcels(self):
        p = self.parcels
        lam = self.barycentric()
        vg = self.interp.value(self.gas.u, p.cell, lam)
        gradp = self.interp.grad(self.gas.p, p.cell, lam)
        eps_p = np.clip(self.interp.value(self.eps_p, p.cell, lam), 0.0, 0.999)
        return lam, vg, gradp, eps_p

    # -- one step --------------------------------------------------------------------------
    def step(self):
        dt, par, gas = self.dt, self.case.particles, self.case.gas
        p = self.parcels
        tic = _time.perf_counter()
        self.health.start_step()
        if self.nstep % SORT_EVERY == 0:
            p.sort_by_cell()
        lam, vg, gradp, eps_p = self._gas_at_parcels()
        slip = np.linalg.norm(vg - p.v, axis=1)
        D = self.drag(1.0 - eps_p, slip, p.d, gas.density, gas.viscosity, p.rho, par.eps_cp)
        p.extra["D"] = D
        m = p.mass()
        a_other = self.g_eff[None, :] - gradp / p.rho[:, None]
        v_star = (p.v + dt * (D[:, None] * vg + a_other)) / (1.0 + D * dt)[:, None]
        if self.damping.active:
            v_bar, u_sqr = self._local_velocity_statistics(v_star, lam)
            v_star = self.damping.apply(v_star, v_bar, dt, eps_p=eps_p, u_sqr=u_sqr)
        if self.friction is not None:
            tau_p = (self.stress.tau(eps_p) if self.phi is None
                     else self.interp.value(self.phi, p.cell, lam))
            eps_w = eps_p
            if self.column_load is not None:
                self.column_load.update(p.x, p.volume())
                tau_p, eps_w = self.column_load.pressing(p.x, tau_p, eps_p)
                if self._wall_points is not None and len(self._wall_points):
                    self.frictional.press_walls(self.column_load.at(self._wall_points),
                                                self.friction.janssen_k)
            v_star = self.friction.apply(v_star, tau_p, eps_w, p.rho, D, dt)
        # what the parcels received from the gas this step, deposited where they were; the gas
        # feels -beta v_g + (beta v_p): drag implicit in the gas too
        mD = m * D
        beta, f_p = self.proj.deposit_fields([mD, mD[:, None] * v_star], p, lam=lam,
                                             filtered=self.filtered)
        self.timing["coupling"] += _time.perf_counter() - tic
        tic = _time.perf_counter()
        p.v = v_star
        self._move(dt * v_star)
        budget = self.discharge.count["outlet"] - self.fed
        xs, vs = self.feed.inject(p.x, p.v, p.volume(), self.comm, budget=budget,
                                  generate=self.feed_comm is not None)
        self.fed += self._place(xs, vs, self.feed_comm)
        self.timing["parcels"] += _time.perf_counter() - tic
        # implicit packing on the predicted volume fraction
        tic = _time.perf_counter()
        p = self.parcels
        if self.packing.eps_sub > 0.0 and self.filtered:
            raw = self.proj.eps_p(p, lam=self.barycentric(), filtered=False)
            eps_f = self.deposit_eps(raw)
            eps_star = self.packing.sub_filter_target(eps_f, raw)
        else:
            eps_f = eps_star = self.deposit_eps()
        coef = self.packing.coefficient(eps_f, beta, dt)
        self.timing["coupling"] += _time.perf_counter() - tic
        if self.frictional.active:
            self._packing_and_friction(eps_star, coef, dt)
        else:
            self._packing(eps_star, coef, dt)
        self._gas_step(beta, f_p)

    def _packing(self, eps_star, coef, dt):
        """The packing alone (the paper's model): phi, and each parcel's correction du."""
        tic = _time.perf_counter()
        p = self.parcels
        self.phi = self.packing.solve(eps_star, dt, coef=coef)
        self._record_packing(self.packing.iterations)
        lam = self.barycentric()
        eps_here = self.interp.value(eps_star, p.cell, lam)
        grad_phi = self.packing.gradient_at(self.phi, self.interp, p.cell, lam)
        du = self.packing.correction_velocity(grad_phi, eps_here, p.extra["D"], dt)
        self.timing["coupling"] += _time.perf_counter() - tic
        tic = _time.perf_counter()
        # the same du for the velocity and the position: a parcel's velocity is the one it
        # moved with (see the module docstring, step 6)
        p.v = p.v + du
        self._move(dt * du)
        self.timing["parcels"] += _time.perf_counter() - tic

    def _record_packing(self, iterations):
        """The packing's Newton iterations of this step into the stats, its last solve into
        the solver health."""
        pk = self.packing
        self.stats["packing_iterations"] += iterations
        self.health.record("packing", pk.converged, pk.iterations >= getattr(pk, "max_it", 1)
                           and not pk.converged, pk.residual)

    def _gas_step(self, beta, f_p):
        """Steps 7-9 (beta, f_p: the drag's deposit of step 3): the parcels' deposit, the gas,
        the time and the ledger."""
        tic = _time.perf_counter()
        self.gas.roll_eps_g()
        p = self.parcels
        vol = p.volume()
        eps, j_p = self.proj.deposit_fields([vol, vol[:, None] * p.v], p, lam=self.barycentric(),
                                            filtered=self.filtered)
        self._set_eps(eps)
        self.gas.set_coupling(beta=beta.x.array, f_p=f_p.x.array, j_p=j_p.x.array)
        self.timing["coupling"] += _time.perf_counter() - tic
        tic = _time.perf_counter()
        g = self.gas.step()
        for name, rel in self.gas.residuals.items():
            self.health.record(f"gas_{name}", True, False, rel)
        self.timing["gas"] += _time.perf_counter() - tic
        self.timing["gas_assemble"] += g.get("assemble", 0.0)
        self.timing["gas_solve"] += g.get("solve", 0.0)
        self.t += self.dt
        self.nstep += 1
        self.check_balance()

    def _packing_and_friction(self, eps_star, coef, dt):
        """The packing and the frictional stress in one balance (fempic.models.balance); the
        parcels get the velocity change of both and move by dt times it."""
        tic = _time.perf_counter()
        p, bal = self.parcels, self.balance
        lam = self.barycentric()
        weights = p.mass() * (1.0 + p.extra["D"] * dt)     # the implicit drag's, as in step 3
        self.phi, dv = bal.solve(p, lam, weights, eps_star, coef, dt)
        fr = self.frictional
        self._record_packing(bal.packing_iterations)
        self.stats["frictional_iterations"] += bal.frictional_iterations
        self.stats["balance_iterations"] += bal.iterations
        self.health.record("frictional", fr.converged, not fr.converged and
                           fr.iterations >= getattr(fr, "max_it", 1), fr.residual)
        if bal.max_it > 1:
            self.health.record("balance", bal.converged, not bal.converged, bal.change)
        p.v = p.v + dv
        self.timing["coupling"] += _time.perf_counter() - tic
        tic = _time.perf_counter()
        self._move(dt * dv)
        self.timing["parcels"] += _time.perf_counter() - tic

    def _move(self, dx):
        """Displace the parcels by dx with walls, exits and migration; book the exits."""
        p = self.parcels
        x_old = p.x.copy()
        p.x = p.x + dx
        res = self.walls.apply(p, x_old, self.locator)
        mig = migrate(p, res, self.cg, self.comm, walls=self.walls, locator=self.locator)
        self.traffic["parcels_sent"] += mig.sent
        self.traffic["parcels_received"] += mig.received
        # this step's counts over all ranks, in one reduction
        hits, reverted, sent, unclaimed = (int(c) for c in self.comm.allreduce(np.array(
            [res.info.get("wall_hits", 0), mig.reverted, mig.sent,
             len(mig.unclaimed)], dtype=np.int64)))
        self.stats["wall_hits"] += hits
        self.stats["reverted"] += reverted
        self.stats["migrated"] += sent
        if unclaimed:
            raise MassBalanceError(f"{unclaimed} parcels could not be located on any rank")
        gone = p.remove(mig.exited)
        tags = mig.exit_tag[mig.exited]
        self.discharge.record(self.t + self.dt, tags, gone.mass(), self.comm)
        self.ledger.exit(self.comm.allreduce(len(gone)), self.comm.allreduce(float(gone.mass().sum())))

    def _inside(self):
        """Parcels and kg in the domain, over all ranks."""
        return (self.comm.allreduce(len(self.parcels)),
                self.comm.allreduce(float(self.parcels.mass().sum())))

    def check_balance(self):
        """injected = inside + exited, or MassBalanceError; returns (lost parcels, kg)."""
        return self.ledger.check(*self._inside(), f"t = {self.t:.6g} s")

    def mass_balance(self):
        """The ledger as a dict for summary.json (checked first)."""
        n, kg = self._inside()
        lost_n, lost_kg = self.ledger.check(n, kg, "end")
        return {"injected": self.ledger.injected_kg, "inside": kg, "exited": self.ledger.exited_kg,
                "lost": float(lost_n * self.m_parcel),
                "round_off_kg": lost_kg,
                "parcels": {"injected": self.ledger.injected_n, "inside": n,
                            "exited": self.ledger.exited_n, "lost": lost_n},
                "exited_by": {"outlet": self.discharge.mass["outlet"],
                              "inlet": self.discharge.mass["inlet"]}}
