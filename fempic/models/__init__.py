"""Sub-models selected by name from the case file (fempic.registry): drag, particle stress,
packing, collision damping, side-wall friction, frictional stress."""
