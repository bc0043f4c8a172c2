"""What a run measures and writes: observables (the rig's camera, m_dot, k, zones, Delta),
measured data (CSV, PIVlab), outputs (XDMF, JSON) and plots (PNG)."""
