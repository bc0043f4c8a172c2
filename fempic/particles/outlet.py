"""The discharge: the rig's L-valve, modelled as an orifice, and the count of what leaves.

The rig's L-valve, aerated from below, sets how fast the beads leave the channel; the apparent
mass flux m_dot = (mass flow rate) / (width x depth) is what the scale measures.  fempic
replaces the valve by the simplest device with the same role: a discharge section of the
channel's width below y = 0 whose flat bottom is closed except for a centred slot orifice of
width `outlet.width` (meshes/channel.geo).  The gas there is at ambient pressure; parcels that
cross the orifice leave the domain.  Nothing prescribes the flow rate: it follows from gravity,
the particle stress (p_s, beta, eps_cp), the drag of the air that has to replace the beads, and
the orifice width, which is the control parameter set to match a measured flux (as the rig's
operator sets the aeration).  In a frictionless MP-PIC bed, the orifice acts as a Torricelli-
like constriction whose throughput is limited by the packing stress and by the gas drag.

`Discharge` keeps the ledger of parcels that leave through the outlet (tag 3) and the inlet
(tag 2, parcels pushed up into the silo), with their mass and the time they left.
"""
from __future__ import annotations

import numpy as np

from fempic.fem.geometry import TAGS
from fempic.observe.observables import MassFluxMeter
from fempic.registry import Coefficient, Model, declare

OUTLET = declare("outlet", "the L-valve's stand-in at the bottom of the discharge section",
                 default="orifice")


class Outlet(Model):
    """What every outlet model has: the slot's width in the discharge section's flat bottom
    (meshes/channel.geo cuts it for every model; tag 3)."""

    coefficients = (Coefficient("width", 0.0113, "m", "orifice width (the control parameter; "
                                "m_dot is a result)", lo=0.0, lo_open=True),)

    def __init__(self, width=0.0113):
        self.width = float(width)

    def boundaries(self, tags, gdim):  # pragma: no cover - every model defines it
        raise NotImplementedError


@OUTLET.register("orifice")
class Orifice(Outlet):
    """The default: the slot orifice is open.  Gas: p = 0 (ambient) there; parcels crossing
    it leave the domain (counted); the granular pressure vanishes there (phi = 0)."""

    def boundaries(self, tags, gdim):
        return dict(pressure={tags["inlet"]: 0.0, tags["outlet"]: 0.0}, velocity={},
                    noslip=(tags["walls"], tags["obstacle"]),
                    particle_walls=(tags["walls"], tags["obstacle"], tags["inlet"]),
                    particle_exits=(tags["outlet"],), packing_open=(tags["outlet"],))


@OUTLET.register("closed")
class Closed(Outlet):
    """The valve shut: the orifice is a wall for gas (no slip) and parcels.  A bed settles
    and stays (the settling-bed verification)."""

    def boundaries(self, tags, gdim):
        return dict(pressure={tags["inlet"]: 0.0}, velocity={},
                    noslip=(tags["walls"], tags["obstacle"], tags["outlet"]),
                    particle_walls=(tags["walls"], tags["obstacle"], tags["inlet"], tags["outlet"]),
                    particle_exits=(), packing_open=())


@OUTLET.register("distributor")
class Distributor(Outlet):
    """A porous gas distributor in place of the orifice (a fluidised bed; the L-valve's
    aeration): parcels reflect, gas enters upward with the velocity `aeration` (m/s, the
    gas velocity v_g at the distributor; its superficial velocity is eps_g v_g there).
    outlet.width = geometry.width makes it span the whole bottom."""

    coefficients = (Coefficient("aeration", 0.0, "m/s", "gas velocity entering through the "
                                "distributor (upward > 0)"),)

    def __init__(self, width=0.0113, aeration=0.0):
        super().__init__(width)
        self.aeration = float(aeration)

    def boundaries(self, tags, gdim):
        U = self.aeration

        def inflow(x):
            v = np.zeros((gdim, x.shape[1]))
            v[1] = U
            return v
        return dict(pressure={tags["inlet"]: 0.0}, velocity={tags["outlet"]: inflow},
                    noslip=(tags["walls"], tags["obstacle"]),
                    particle_walls=(tags["walls"], tags["obstacle"], tags["inlet"], tags["outlet"]),
                    particle_exits=(), packing_open=())




class Discharge:
    """Counts every parcel that leaves the domain, by boundary, with time stamps."""

    def __init__(self, area):
        self.area = float(area)         # channel cross-section width x depth, m^2
        self.count = {"outlet": 0, "inlet": 0}
        self.mass = {"outlet": 0.0, "inlet": 0.0}
        self.meter = MassFluxMeter(self.area)   # kg through the outlet, time-stamped

    def state(self) -> dict:
        return {"discharge.count": np.array([self.count["outlet"], self.count["inlet"]]),
                "discharge.mass": np.array([self.mass["outlet"], self.mass["inlet"]]),
                "discharge.events": np.array([self.meter._t, self.meter._m]).reshape(2, -1)}

    def load_state(self, state) -> None:
        (self.count["outlet"], self.count["inlet"]) = (int(v) for v in state["discharge.count"])
        (self.mass["outlet"], self.mass["inlet"]) = (float(v) for v in state["discharge.mass"])
        t, m = state["discharge.events"]
        self.meter._t, self.meter._m = [float(v) for v in t], [float(v) for v in m]

    def record(self, t, tags, masses, comm):
        """Book the parcels that left this step (tags: boundary tag of each; global sums)."""
        local = np.array([
            np.count_nonzero(tags == TAGS["outlet"]), np.count_nonzero(tags == TAGS["inlet"]),
            float(np.sum(masses[tags == TAGS["outlet"]])), float(np.sum(masses[tags == TAGS["inlet"]])),
            np.count_nonzero((tags != TAGS["outlet"]) & (tags != TAGS["inlet"]))])
        total = np.empty_like(local)
        comm.Allreduce(local, total)
        if total[4] != 0:
            raise RuntimeError(f"{int(total[4])} parcels left through a boundary that is not an exit")
        self.count["outlet"] += int(total[0])
        self.count["inlet"] += int(total[1])
        self.mass["outlet"] += total[2]
        self.mass["inlet"] += total[3]
        if total[0]:
            self.meter.add(t, total[2])
